"""The renderer's output for fixed seeds is pinned: a refactor of the generator (module
split, one round-cone intersection, one mirroring) must leave every pixel and label alone.

The digests in tests/fixtures/render_digest.json were recorded on the code before the
refactor (`python tests/test_render_bytes.py --record`). They hash decoded pixels and
array bytes, not PNG or zip bytes, so a different zlib does not matter; another numpy or
OpenCV build may round differently (SIMD paths, resampling), so the test skips, with the
versions, where those differ from the recorded ones.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "render_digest.json"
HEADSET_ARGS = ["synth", "--domain", "headset", "--rig", str(ROOT / "rigs" / "headset1.json"),
                "--frames", "2", "--test-frac", "0.5", "--train-frac", "0", "--left-frac", "0.5",
                "--object-prob", "0.5", "--workers", "1", "--quiet", "--seed", "11"]
SOURCE_ARGS = ["synth", "--domain", "source", "--count", "3", "--test-frac", "0",
               "--object-prob", "1.0", "--workers", "1", "--quiet", "--seed", "11"]


def _sha(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def tree_digest(root: Path) -> dict[str, str]:
    """sha256 of every file of a generated set: PNGs by their decoded pixels, npz archives
    by each array, other files by their bytes."""
    out = {}
    for p in sorted(root.rglob("*")):
        if not p.is_file():
            continue
        rel = str(p.relative_to(root))
        if p.suffix == ".png":
            out[rel] = _sha(cv2.imread(str(p), cv2.IMREAD_UNCHANGED))
        elif p.suffix == ".npz":
            with np.load(p, allow_pickle=False) as z:
                for k in sorted(z.files):
                    out[f"{rel}:{k}"] = _sha(z[k])
        else:
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def raycast_digest() -> dict[str, str]:
    """Ray casts of one sampled scene, culled and exhaustive, and its occlusion labels."""
    from adapter.data.crops import crop_intrinsics, crop_rays
    from adapter.data.hand_surface import occlusion
    from adapter.data.raycast import raycast
    from adapter.data.rig import load_rig
    from adapter.data.scenes import sample_headset_scene
    from handpose.crop import box_to_affine, square_box

    rig = load_rig(ROOT / "rigs" / "headset1.json")
    scene, _ = sample_headset_scene(np.random.default_rng(4), rig, side="left", object_prob=1.0)
    cam = rig.cameras[1]
    prims = scene.prims.transform(cam.R, cam.t)
    joints = scene.joints @ cam.R.T + cam.t
    uv = joints[:, :2] / joints[:, 2:3] * np.diag(cam.K)[:2] + cam.K[:2, 2]
    rd = crop_rays(crop_intrinsics(cam.K, box_to_affine(square_box(uv, 1.3), 48)), 48)
    t, idx, normal = raycast(prims, rd)
    out = {"raycast:culled": _sha(t, idx, normal)}
    # The exhaustive cast is compared to the micrometre: it is the same algebra in another
    # order of floating-point operations; which of two primitives sharing a sphere "wins"
    # a tie is not part of its contract, so only distance and normal are compared.
    t, _, normal = raycast(prims, rd, cull=False)
    out["raycast:exhaustive"] = _sha(np.round(t, 6), np.round(normal, 9))
    out["occlusion"] = _sha(occlusion(prims, joints, scene.radii))
    return out


def digest(tmp: Path) -> dict[str, str]:
    from adapter.data.__main__ import main as cli

    out = dict(raycast_digest())
    for name, args in (("headset", HEADSET_ARGS), ("source", SOURCE_ARGS)):
        assert cli(args + ["--out", str(tmp / name)]) == 0
        out.update({f"{name}/{k}": v for k, v in tree_digest(tmp / name).items()})
    return out


def versions() -> dict[str, str]:
    return {"numpy": np.__version__, "opencv": cv2.__version__}


def test_renderer_output_is_unchanged_for_fixed_seeds(tmp_path):
    recorded = json.loads(FIXTURE.read_text())
    if recorded["versions"] != versions():
        pytest.skip(f"digests recorded with {recorded['versions']}, this is {versions()}")
    got = digest(tmp_path)
    assert sorted(got) == sorted(recorded["digest"])
    changed = [k for k in sorted(got) if got[k] != recorded["digest"][k]]
    assert not changed, f"renderer output changed for: {changed}"


if __name__ == "__main__":
    import tempfile

    if sys.argv[1:] != ["--record"]:
        sys.exit("usage: python tests/test_render_bytes.py --record")
    with tempfile.TemporaryDirectory() as d:
        FIXTURE.parent.mkdir(exist_ok=True)
        FIXTURE.write_text(json.dumps({"versions": versions(), "digest": digest(Path(d))},
                                      indent=1, sort_keys=True) + "\n")
    print(f"wrote {FIXTURE}")
