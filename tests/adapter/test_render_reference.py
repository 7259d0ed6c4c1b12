"""The renderer's output for fixed seeds is pinned: a refactor of the generator (module
split, one round-cone intersection, one mirroring) must leave every pixel and label alone,
to within what another CPU's floating point moves.

tests/fixtures/render_reference.npz holds the outputs themselves (every decoded image, every
annotation array, the ray casts of one scene, 0.3 MB), recorded with
`python tests/adapter/test_render_reference.py --record` (on 2026-12-20, from code that still
reproduced the earlier digests of the pre-refactor generator). They are compared to
tolerances of 10x the largest drift that `python -m bench.bench_isa_drift --record` measured
with SIMD features taken away one by one (numpy, OpenBLAS, OpenCV, torch; a smaller CPU can
only have fewer), recorded beside the fixture in render_reference.drift.json. On an AMD EPYC
with AVX2 it was: one value of one image one grey level off (OpenCV held to SSE3), ray-cast
distances 5.5e-12 relative (OpenBLAS held to Nehalem), no label or index changed. The tests
at the end show that a one-line change to the shading, a pixel's shift of an image, a
twentieth of a pixel on the 2D labels or one flipped visibility flag still fail the
comparison.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np

from tests.support.drift import ImageDrift, exact_drift, float_drift, image_drift

ROOT = Path(__file__).resolve().parents[2]
FIXTURE = ROOT / "tests" / "fixtures" / "render_reference.npz"
DRIFT = FIXTURE.with_suffix(".drift.json")  # written by bench.bench_isa_drift --record
HEADSET_ARGS = ["synth", "--domain", "headset", "--rig", str(ROOT / "rigs" / "headset1.json"),
                "--frames", "2", "--test-frac", "0.5", "--train-frac", "0", "--left-frac", "0.5",
                "--object-prob", "0.5", "--workers", "1", "--quiet", "--seed", "11"]
SOURCE_ARGS = ["synth", "--domain", "source", "--count", "3", "--test-frac", "0",
               "--object-prob", "1.0", "--workers", "1", "--quiet", "--seed", "11"]

FACTOR = 10  # tolerance = FACTOR x the largest drift measured
# Where a kind of output showed no drift at all: one grey level on one value of an image, and
# a few float32 ulps (1e-6 relative) on a float array, rather than bit-for-bit.
IMAGE_FLOOR = (1, 1)
FLOAT_FLOOR = 1e-6


def tolerances() -> dict[str, float]:
    """The measured drift of render_reference.drift.json, times FACTOR, floored."""
    d = json.loads(DRIFT.read_text())["drift"]
    return {"image_max_levels": FACTOR * max(d["image_max_levels"], IMAGE_FLOOR[0]),
            "image_max_values": FACTOR * max(d["image_max_values"], IMAGE_FLOOR[1]),
            "float": max(FACTOR * d["float"], FLOAT_FLOOR),
            "exact_differences": FACTOR * d["exact_differences"]}


def tree_outputs(root: Path) -> dict[str, np.ndarray]:
    """Every file of a generated set as arrays: PNGs decoded, npz archives by array, JSON as
    its text."""
    out = {}
    for p in sorted(root.rglob("*")):
        if not p.is_file():
            continue
        rel = str(p.relative_to(root))
        if p.suffix == ".png":
            out[rel] = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        elif p.suffix == ".npz":
            with np.load(p, allow_pickle=False) as z:
                out.update({f"{rel}:{k}": z[k] for k in z.files})
        else:
            out[rel] = np.array(p.read_text())
    return out


def raycast_outputs() -> dict[str, np.ndarray]:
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
    out = {"raycast:culled:t": t, "raycast:culled:index": idx, "raycast:culled:normal": normal}
    # The exhaustive cast is the same algebra in another order: which of two primitives
    # sharing a sphere "wins" a tie is not part of its contract, so only distance and normal.
    t, _, normal = raycast(prims, rd, cull=False)
    out.update({"raycast:exhaustive:t": t, "raycast:exhaustive:normal": normal})
    out["occlusion"] = occlusion(prims, joints, scene.radii)
    return out


def render_outputs(tmp: Path) -> dict[str, np.ndarray]:
    """What the fixture records: the ray casts, and a small headset set and source set."""
    from adapter.data.__main__ import main as cli

    out = raycast_outputs()
    for name, args in (("headset", HEADSET_ARGS), ("source", SOURCE_ARGS)):
        assert cli(args + ["--out", str(tmp / name)]) == 0
        out.update({f"{name}/{k}": v for k, v in tree_outputs(tmp / name).items()})
    return out


def drifts(got: dict[str, np.ndarray], want: dict[str, np.ndarray]) -> dict[str, object]:
    """Per key: ImageDrift for uint8 images, float drift for float arrays, else the number of
    elements that differ."""
    out: dict[str, object] = {}
    for k, w in want.items():
        g = got[k]
        if w.dtype == np.uint8:
            out[k] = image_drift(g, w)
        elif np.issubdtype(w.dtype, np.floating):
            out[k] = float_drift(g, w)
        else:
            out[k] = exact_drift(g, w)
    return out


def out_of_tolerance(got: dict[str, np.ndarray], want: dict[str, np.ndarray]) -> dict[str, object]:
    """The keys (with their drift) that the tolerances above do not allow."""
    bad: dict[str, object] = {k: "missing" for k in want if k not in got}
    bad.update({k: "not recorded" for k in got if k not in want})
    tol = tolerances()
    for k, d in drifts({k: v for k, v in got.items() if k in want},
                       {k: v for k, v in want.items() if k in got}).items():
        if isinstance(d, ImageDrift):
            ok = d.within(tol["image_max_levels"], tol["image_max_values"])
        else:
            ok = d <= (tol["float"] if isinstance(d, float) else tol["exact_differences"])
        if not ok:
            bad[k] = d
    return bad


def load_fixture() -> dict[str, np.ndarray]:
    with np.load(FIXTURE, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def versions() -> dict[str, str]:
    return {"numpy": np.__version__, "opencv": cv2.__version__}


def test_renderer_output_is_unchanged_for_fixed_seeds(tmp_path):
    want = load_fixture()
    recorded = json.loads(str(want.pop("versions")))
    bad = out_of_tolerance(render_outputs(tmp_path), want)
    assert not bad, f"renderer output changed (recorded with {recorded}, this is {versions()}): {bad}"


def test_a_one_line_change_to_the_shading_fails_the_comparison(tmp_path, monkeypatch):
    """The tolerances still see a real change: shaded colour 2 % brighter (one line of
    `shading.shade`), which moves a few grey levels on the hand only."""
    import adapter.data.render as render

    shade = render.shade
    monkeypatch.setattr(render, "shade", lambda *a, **k: 1.02 * shade(*a, **k))
    want = load_fixture()
    want.pop("versions")
    bad = out_of_tolerance(render_outputs(tmp_path), want)
    images = [k for k in bad if k.endswith(".png")]
    assert images and not any(":" in k for k in bad), bad  # pixels changed, labels did not


def test_tolerances_see_a_one_pixel_shift_and_one_flipped_label():
    want = load_fixture()
    want.pop("versions")
    img = "source/train/images/000000_cam.png"
    uv = "headset/adapt/annotations.npz:uv"
    vis = "headset/adapt/annotations.npz:visible"
    got = dict(want)
    got[img] = np.roll(want[img], 1, axis=1)
    got[uv] = want[uv] + np.float32(0.05)  # a twentieth of a pixel on every joint
    got[vis] = want[vis].copy()
    got[vis][0, 3] = ~got[vis][0, 3]
    assert sorted(out_of_tolerance(got, want)) == sorted([img, uv, vis])


if __name__ == "__main__":
    import tempfile

    if sys.argv[1:] != ["--record"]:
        sys.exit("usage: python tests/adapter/test_render_reference.py --record")
    with tempfile.TemporaryDirectory() as d:
        FIXTURE.parent.mkdir(exist_ok=True)
        outputs = render_outputs(Path(d))
        np.savez_compressed(FIXTURE, versions=np.array(json.dumps(versions())), **outputs)
    print(f"wrote {FIXTURE} ({FIXTURE.stat().st_size / 1e6:.2f} MB, {len(outputs)} arrays)")
