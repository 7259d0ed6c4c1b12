"""Stream boxes: from the last answer's 2D joints, forgotten when stale, when the hand left
the image, or when too many streams are open."""

import time

import numpy as np

from handpose.crop import square_box
from service.streams import StreamTracker


def joints_2d(cx: float, cy: float) -> np.ndarray:
    return np.random.default_rng(0).uniform(-40, 40, (21, 2)) + [cx, cy]


def test_boxes_come_from_the_last_answer():
    t = StreamTracker(margin=1.5, ttl_s=10, max_streams=4)
    assert t.boxes("a") is None
    uv1, uv2 = joints_2d(300, 200), joints_2d(200, 200)
    t.record("a", uv1, uv2, (480, 640), (480, 640))
    b1, b2 = t.boxes("a")
    assert np.allclose(b1, square_box(uv1, 1.5)) and np.allclose(b2, square_box(uv2, 1.5))
    assert t.boxes("b") is None


def test_hand_out_of_the_image_forgets_the_stream():
    t = StreamTracker()
    t.record("a", joints_2d(300, 200), joints_2d(200, 200), (480, 640), (480, 640))
    t.record("a", joints_2d(300, 200), joints_2d(2000, 200), (480, 640), (480, 640))
    assert t.boxes("a") is None


def test_stale_and_least_recent_streams_are_dropped():
    t = StreamTracker(ttl_s=0.05, max_streams=2)
    for name in ("a", "b", "c"):
        t.record(name, joints_2d(300, 200), joints_2d(200, 200), (480, 640), (480, 640))
    assert t.boxes("a") is None and t.boxes("c") is not None  # "a" was least recent
    time.sleep(0.1)
    assert t.boxes("c") is None
