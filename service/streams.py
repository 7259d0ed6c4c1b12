"""Streams: a client sending consecutive frames names a stream; a request of it without
boxes takes its boxes from the previous answer's 2D joints, grown by a margin (as MediaPipe
tracks between detections), so full frames need no hand detector after the first box."""

from __future__ import annotations

import collections
import threading
import time

import numpy as np

from handpose.crop import square_box
from service.engine import ImageError, check_box


def _usable(box: np.ndarray, shape: tuple[int, int]) -> bool:
    try:
        check_box(box, shape[0], shape[1], "box")
    except ImageError:
        return False
    return True


class StreamTracker:
    """Boxes per stream id, least recently used dropped past `max_streams`, forgotten after
    `ttl_s` unseen. Thread-safe (answers are recorded from request handlers)."""

    def __init__(self, margin: float = 1.5, ttl_s: float = 10.0, max_streams: int = 1024):
        self.margin, self.ttl_s, self.max_streams = margin, ttl_s, max_streams
        self._boxes: collections.OrderedDict[str, tuple[float, np.ndarray, np.ndarray]] = collections.OrderedDict()
        self._lock = threading.Lock()

    def boxes(self, stream: str) -> tuple[np.ndarray, np.ndarray] | None:
        """The boxes (view 1, view 2) for the stream's next request, or None."""
        with self._lock:
            entry = self._boxes.get(stream)
            if entry is None:
                return None
            if time.monotonic() - entry[0] > self.ttl_s:
                del self._boxes[stream]
                return None
            return entry[1].copy(), entry[2].copy()

    def forget(self, stream: str) -> None:
        """Drop the stream's boxes (its last answer found no hand)."""
        with self._lock:
            self._boxes.pop(stream, None)

    def record(self, stream: str, uv1: np.ndarray, uv2: np.ndarray,
               shape1: tuple[int, int], shape2: tuple[int, int]) -> None:
        """Keep boxes from this answer's 2D joints (21, 2) px per view; a box that left its
        image (hand gone) forgets the stream, so the next request falls back to its own rule."""
        box1, box2 = square_box(uv1, self.margin), square_box(uv2, self.margin)
        with self._lock:
            if not (_usable(box1, shape1) and _usable(box2, shape2)):
                self._boxes.pop(stream, None)
                return
            self._boxes[stream] = (time.monotonic(), box1, box2)
            self._boxes.move_to_end(stream)
            while len(self._boxes) > self.max_streams:
                self._boxes.popitem(last=False)
