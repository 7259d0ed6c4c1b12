"""A bundle swap under 16 concurrent clients: no request dropped, every answer names the
bundle that computed it (the new bundle's reference bone is doubled, so its millimetres are
too), and a corrupt upload during the load is refused while the old bundle keeps serving."""

import os
import threading
import time

import numpy as np
import pytest

from tests.support.bundles import upload, variant
from tests.support.server import start_server, stb_crops

CLIENTS = 16
SECONDS = float(os.environ.get("S2DHAND_TEST_SWAP_SECONDS", "10"))


@pytest.mark.slow
def test_swap_under_load(tmp_path):
    server = start_server(tmp_path / "data", max_queue=64)
    c1, c2 = stb_crops()
    files = {"view1": ("1.png", c1, "image/png"), "view2": ("2.png", c2, "image/png")}
    answers: list[list[tuple[str, float]]] = [[] for _ in range(CLIENTS)]
    failures: list[str] = []
    stop = threading.Event()

    def client(i: int):
        with server.client() as c:
            while not stop.is_set():
                try:
                    r = c.post("/v1/pose", files=files, data={"hand": "left"})
                except Exception as exc:  # a dropped connection is a failure too
                    failures.append(f"client {i}: {exc!r}")
                    continue
                if r.status_code != 200:
                    failures.append(f"client {i}: {r.status_code} {r.text[:200]}")
                    continue
                body = r.json()
                answers[i].append((body["bundle_id"], float(np.linalg.norm(body["view1"]["joints_mm"]))))

    try:
        with server.client() as admin:
            old = admin.get("/readyz").json()["bundle_id"]
            archive = variant(tmp_path, "swapped-in")  # reference bone x2
            corrupt = variant(tmp_path, "corrupt", tamper=True)
            threads = [threading.Thread(target=client, args=(i,)) for i in range(CLIENTS)]
            for t in threads:
                t.start()
            time.sleep(SECONDS * 0.3)
            r = upload(admin, corrupt, activate="true")
            assert r.status_code == 422 and r.json()["error"]["code"] == "bundle_invalid", r.text
            time.sleep(SECONDS * 0.2)
            r = upload(admin, archive, activate="true")
            assert r.status_code == 201 and r.json()["active"], r.text
            time.sleep(SECONDS * 0.5)
            stop.set()
            for t in threads:
                t.join(60)
    finally:
        stop.set()
        server.stop()

    assert not failures, failures[:5]
    flat = [a for per in answers for a in per]
    by_bundle = {b: [n for bb, n in flat if bb == b] for b in {b for b, _ in flat}}
    assert set(by_bundle) == {old, "swapped-in"}, set(by_bundle)
    size_old, size_new = np.median(by_bundle[old]), np.median(by_bundle["swapped-in"])
    # Every answer's size matches the bundle it names (old: 1x, new: 2x the reference bone).
    assert np.allclose(by_bundle[old], size_old, rtol=1e-4)
    assert np.allclose(by_bundle["swapped-in"], 2 * size_old, rtol=1e-4)
    for per in answers:  # once a client saw the new bundle it never sees the old one again
        names = [b for b, _ in per]
        if "swapped-in" in names:
            assert old not in names[names.index("swapped-in"):]
    print(f"{len(flat)} answers in {SECONDS:.0f} s from {CLIENTS} clients; {len(by_bundle[old])} old, "
          f"{len(by_bundle['swapped-in'])} new; sizes {size_old:.1f} / {size_new:.1f}")
