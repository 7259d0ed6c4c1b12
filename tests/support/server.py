"""A real `python -m service` on 127.0.0.1 (port 0: the OS picks a free one) in a subprocess,
for the service tests; the URL is read from uvicorn's start-up line."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from handpose.crop import crop_image

ROOT = Path(__file__).resolve().parents[2]
STB = ROOT / "assets" / "stb"
ADMIN_TOKEN = "test-admin-token-0123456789"
LIMITS = {"image_bytes": 1_500_000, "image_pixels": 1_000_000, "request_bytes": 8_000_000}
STARTED = re.compile(r"Uvicorn running on (http://127\.0\.0\.1:\d+)")


@dataclass
class Server:
    proc: subprocess.Popen
    url: str
    data_dir: Path
    log: Path
    token: str | None

    def client(self, **kw) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=kw.pop("timeout", 60.0), **kw)

    def admin(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}

    def log_text(self) -> str:
        return self.log.read_text(errors="replace")

    def stop(self, timeout: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


def start_server(data_dir: Path, token: str | None = ADMIN_TOKEN, ready: bool = True, **settings) -> Server:
    """Start the service and wait until /readyz answers 200 (or fail with its log); with
    ready=False only until it listens."""
    data_dir.mkdir(parents=True, exist_ok=True)
    env = {k: v for k, v in os.environ.items() if not k.startswith("S2DHAND_")}
    env.update({"PYTHONPATH": str(ROOT), "S2DHAND_HOST": "127.0.0.1", "S2DHAND_PORT": "0",
                "S2DHAND_DATA_DIR": str(data_dir), "S2DHAND_LOG_LEVEL": "info"})
    if token is not None:
        env["S2DHAND_ADMIN_TOKEN"] = token
    env.update({f"S2DHAND_{k.upper()}": str(v) for k, v in settings.items()})
    log = data_dir.parent / f"{data_dir.name}.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "service"], cwd=ROOT, env=env, stdout=out,
                                stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 120
    url = None
    while time.monotonic() < deadline and url is None:
        if proc.poll() is not None:
            raise RuntimeError(f"service exited ({proc.returncode}):\n{log.read_text()}")
        match = STARTED.search(log.read_text(errors="replace"))
        url = match.group(1) if match else None
        time.sleep(0.05)
    if url is None:
        proc.kill()
        raise RuntimeError(f"service did not start:\n{log.read_text()}")
    server = Server(proc, url, data_dir, log, token)
    if not ready:
        return server
    with server.client() as c:
        ready = c.get("/readyz")
        if ready.status_code != 200:
            server.stop()
            raise RuntimeError(f"service not ready: {ready.text}\n{server.log_text()}")
    return server


def stb_request() -> tuple[dict, dict]:
    """The STB pair as multipart files and form fields (boxes from assets/stb/boxes.json)."""
    boxes = json.loads((STB / "boxes.json").read_text())
    files = {"view1": ("BB_left_0.png", (STB / "BB_left_0.png").read_bytes(), "image/png"),
             "view2": ("BB_right_0.png", (STB / "BB_right_0.png").read_bytes(), "image/png")}
    data = {"box1": ",".join(repr(v) for v in boxes["BB_left_0.png"]),
            "box2": ",".join(repr(v) for v in boxes["BB_right_0.png"]), "hand": boxes["hand"]}
    return files, data


@pytest.fixture(scope="session")
def service_server(tmp_path_factory) -> Server:
    """One service for the session, with an admin token; a queue of 24 pairs and batches of up
    to 32 pairs per call, so a 25-pair batch meets a full queue whatever the timing; limits
    small enough for a test to pass them cheaply (the STB PNGs are 0.8 MB, 640x480); engine
    calls of at most 4 pairs (the warm-up runs the largest batch: cheaper start-ups)."""
    server = start_server(tmp_path_factory.mktemp("service") / "data", max_queue=24, max_batch_pairs=32, max_batch=4,
                          max_image_bytes=LIMITS["image_bytes"], max_image_pixels=LIMITS["image_pixels"],
                          max_request_bytes=LIMITS["request_bytes"])
    yield server
    server.stop()


# ------------------------------------------------------------ answers and inputs


def png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    assert ok
    return buf.tobytes()


def stb_crops() -> tuple[bytes, bytes]:
    """The STB pair's 128x128 hand crops as PNG (small: for batch requests)."""
    boxes = json.loads((STB / "boxes.json").read_text())
    out = []
    for name in ("BB_left_0.png", "BB_right_0.png"):
        image = cv2.imread(str(STB / name), cv2.IMREAD_COLOR)
        out.append(png(crop_image(image, np.asarray(boxes[name]))[0]))
    return out[0], out[1]


def assert_error(r: httpx.Response, status: int, code: str, field: str | None = "any"):
    assert r.status_code == status, r.text
    body = r.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message", "field"}, body
    assert body["error"]["code"] == code, body
    assert body["error"]["message"]
    if field != "any":
        assert body["error"]["field"] == field, body
