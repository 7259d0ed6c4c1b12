"""Shared pieces of the jobs tests: a tiny folder of pairs of a second synthetic rig (rendered
once per session), a job spec for it, waiting on a job's state, and the jobs API over HTTP
(an archive of pairs, its upload, an error's shape, waiting on a job through GET)."""

from __future__ import annotations

import io
import json
import tarfile
import time
import zipfile
from pathlib import Path

from adapter.paths import BUNDLES_DIR, REPO_ROOT, STB_DIR
from jobstore import TERMINAL, Job, JobStore
from tests.support.server import ADMIN_TOKEN

# Tiny and fp32 (bf16 is emulated on CPUs without native bf16, 130-160 s a step; fixed, not
# "auto", so every machine computes the same).
TINY = {"epochs": 1, "batch_size": 2, "limit": 4, "n_init": 4, "precision": "fp32", "rgr_iters": 5}


def shipped_bundle() -> Path:
    return BUNDLES_DIR / (BUNDLES_DIR / "DEFAULT").read_text().strip()


def export_synthetic_bundles(out: Path) -> Path:
    """A bundles folder (as `S2DHAND_SHIPPED_BUNDLES_DIR`) whose default is the synthetic-only
    model, models/pretrained/detnet_light.pt with the argmax read-out it was trained with, on
    the STB layout. The jobs tests adapt on pairs of a synthetic rig for 2 steps and need the
    check to accept; on 4 held-out pairs that is a coin toss. Measured: the shipped default
    (distilled on real crops, 8-9 mm worse on the synthetic headsets) was rejected (1.7 degrees
    more disagreement for 0.7 mm better agreement), and so was detnet_light.pt with the weighted
    read-out (epipolar error 13.1 px against the baseline's 12.0, nothing better). The check and
    its rule are tested on their own (tests/jobs/test_check.py); these tests are about the job's life."""
    from adapter.checkpoint import set_readout
    from adapter.export.cli import main as export_main

    checkpoint = set_readout(REPO_ROOT / "models" / "pretrained" / "detnet_light.pt", "argmax",
                             out / "detnet_light_argmax.pt")
    assert export_main(["--checkpoint", str(checkpoint), "--layout", "stb", "--rotation", "identity",
                        "--intrinsics", "stb", "--out", str(out / "bundles"), "--default"]) == 0
    return out / "bundles"


def render_pairs(out: Path, frames: int = 20, rig: str = "headset2", seed: int = 3) -> tuple[Path, dict]:
    """`frames` pairs (top_left, top_right) of rigs/<rig>.json as a folder of pairs with
    crops.json; returns (folder, intrinsics {K1, K2, image_size1, image_size2})."""
    from adapter.check import write_pair_folder
    from adapter.data.rig import load_rig
    from adapter.data.synth import Config, generate

    root = out / f"{rig}_set"
    generate(Config(domain="headset", out=root, seed=seed, rig=load_rig(REPO_ROOT / "rigs" / f"{rig}.json").spec,
                    splits={"adapt": frames}, workers=1), progress=False)
    pairs = out / f"{rig}_pairs"
    intr = write_pair_folder(root, "adapt", ("top_left", "top_right"), pairs)
    (out / f"{rig}_intrinsics.json").write_text(json.dumps(intr))
    return pairs, intr


def stb_pairs(folder: Path, n: int = 16, seed: int = 0) -> Path:
    """A folder of n real pairs, cheaply (view1/NAME.png beside view2/NAME.png, as the README
    asks for): crops of the STB pair around its boxes (assets/stb/boxes.json), shifted and
    scaled a little, mirrored to a right hand."""
    import cv2
    import numpy as np

    from handpose.crop import crop_image

    rng = np.random.default_rng(seed)
    labelled = json.loads((STB_DIR / "boxes.json").read_text())
    images = [cv2.imread(str(STB_DIR / name))[..., ::-1] for name in ("BB_left_0.png", "BB_right_0.png")]
    boxes = [np.asarray(labelled[name], float) for name in ("BB_left_0.png", "BB_right_0.png")]
    for view in ("view1", "view2"):
        (folder / view).mkdir(parents=True, exist_ok=True)
    for i in range(n):
        shift, scale = rng.uniform(-12, 12, 2), rng.uniform(0.92, 1.08)
        for view, image, box in zip(("view1", "view2"), images, boxes):
            centre, half = (box[:2] + box[2:]) / 2 + shift, (box[2:] - box[:2]) / 2 * scale
            crop, _ = crop_image(image, np.concatenate([centre - half, centre + half]))
            cv2.imwrite(str(folder / view / f"{i:04d}.png"), np.ascontiguousarray(crop[:, ::-1, ::-1]))
    return folder


def job_spec(data: Path, pairs: Path, layout: str = "headset2-top", settings: dict | None = None,
             intrinsics: dict | None = None, job_dir: str = "j") -> dict:
    base = shipped_bundle()
    return {"layout": layout, "source": {"kind": "dataset", "name": pairs.name}, "pairs_dir": str(pairs),
            "work_dir": str(data / "jobs" / job_dir), "base_bundle_id": base.name, "base_bundle_dir": str(base),
            "bundles_dir": str(data / "bundles"), "settings": dict(TINY if settings is None else settings),
            "intrinsics": intrinsics, "min_pairs": 8}


def wait_for(store: JobStore, job_id: str, pred, timeout_s: float = 900.0, poll_s: float = 0.5) -> Job:
    """Poll until pred(job) holds; AssertionError (with the job's events) on timeout."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        job = store.get(job_id)
        if pred(job):
            return job
        time.sleep(poll_s)
    raise AssertionError(f"job {job_id} stuck in {store.get(job_id).state}: {store.events(job_id)[-5:]}")


# ------------------------------------------------------------ the jobs API over HTTP


def archive(folder: Path, fmt: str = "tar.gz", names: int | None = None, prefix: str = "pairs") -> bytes:
    """The folder of pairs (view1/, view2/, crops.json) as a .tar.gz / .tar / .zip."""
    files = sorted(p for p in folder.rglob("*") if p.is_file())
    if names is not None:
        keep = {p.stem for p in sorted((folder / "view1").iterdir())[:names]}
        files = [p for p in files if p.suffix != ".png" or p.stem in keep]
    buf = io.BytesIO()
    if fmt == "zip":
        with zipfile.ZipFile(buf, "w") as z:
            for p in files:
                z.write(p, f"{prefix}/{p.relative_to(folder)}")
    else:
        with tarfile.open(fileobj=buf, mode="w:gz" if fmt == "tar.gz" else "w") as t:
            for p in files:
                t.add(p, f"{prefix}/{p.relative_to(folder)}")
    return buf.getvalue()


def upload(client, data: bytes, layout: str = "headset2-top", settings: dict | None = None, name="pairs.tar.gz",
           token: str | None = ADMIN_TOKEN):
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return client.post("/v1/adaptations", headers=headers, files={"pairs": (name, data, "application/octet-stream")},
                       data={"layout": layout, "settings": json.dumps(TINY if settings is None else settings)})


def wait_for_job(client, job_id: str, pred, timeout_s: float = 900):
    """Poll GET /v1/adaptations/{job_id} over HTTP until pred(job) holds."""
    h = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        job = client.get(f"/v1/adaptations/{job_id}", headers=h).json()
        if pred(job):
            return job
        time.sleep(0.5)
    raise AssertionError(f"job stuck: {job}")


def start_layout_job(client, folder: Path, intrinsics: dict, layout: str = "headset2-top") -> str:
    """Register `layout` with its intrinsics, upload the folder of pairs as a job for it
    (202 asserted) and return the job's id."""
    h = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    assert client.put("/v1/layout", headers=h, json={"name": layout, "intrinsics": intrinsics}).status_code == 200
    r = upload(client, archive(folder), layout=layout)
    assert r.status_code == 202, r.text
    return r.json()["id"]


def wait_until_settled(client, job_id: str) -> dict:
    """Wait until the job has ended and, if done, its bundle is active (or it was refused)."""
    return wait_for_job(client, job_id, lambda j: j["state"] in TERMINAL and (j["state"] != "done" or j["activated"]))
