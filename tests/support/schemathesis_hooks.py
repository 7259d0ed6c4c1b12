"""schemathesis generators for what the OpenAPI schema names but no JSON Schema can check: the
values of the service's custom formats and media types. Loaded by the contract test
(tests/service/test_schema.py, SCHEMATHESIS_HOOKS) and by `st run` from the repository root
(schemathesis.toml). Without them a generator sends random bytes as a PNG and random numbers
as a box, which the service rightly refuses (400 image_undecodable, 422 box_invalid).

  format "image-base64"   a PNG or JPEG, base64            (/v1/pose/json, /v1/pose/batch)
  image/png, image/jpeg   the image parts of /v1/pose
  format "box"            'x0,y0,x1,y1' inside the image, the form field of /v1/pose
  application/gzip        a bundle archive (the shipped bundle: 409 bundle_exists, or stored)
  application/x-tar, zip  a pairs archive of 40 pairs (enough for one batch of 32 after the hold-out)

Boxes in JSON are lists, which no format reaches: before_call moves each list of four numbers
inside the image (the order of its numbers and the image's size are relations between fields).
"""

from __future__ import annotations

import base64
import io
import tarfile
import zipfile
from pathlib import Path

import cv2
import numpy as np
import schemathesis
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parents[2]
# Every drawn image is at least this many px a side, every drawn box at least MIN_BOX: over
# the smallest image and box the service takes.
IMAGE_SIDE, MIN_BOX = 64, 16
PAIRS = 40


def _images(ext: str) -> list[bytes]:
    rng = np.random.default_rng(0)
    out = []
    for h, w in ((64, 64), (72, 96), (96, 80)):
        ok, buf = cv2.imencode(ext, rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
        assert ok
        out.append(buf.tobytes())
    return out


PNGS, JPEGS = _images(".png"), _images(".jpg")


def _bundle_archive() -> bytes:
    """The shipped bundle as its .tar.gz (one top folder named by its id, as the service writes it)."""
    bundles = ROOT / "models" / "bundles"
    bundle_id = (bundles / "DEFAULT").read_text().strip()
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=1) as tar:
        for path in sorted(p for p in (bundles / bundle_id).rglob("*") if p.is_file()):
            tar.add(path, arcname=f"{bundle_id}/{path.relative_to(bundles / bundle_id).as_posix()}")
    return buf.getvalue()


def _pairs() -> dict[str, bytes]:
    flat = [cv2.imencode(".png", np.full((IMAGE_SIDE, IMAGE_SIDE, 3), 40 + 5 * i, np.uint8))[1].tobytes()
            for i in range(PAIRS)]
    return {f"{view}/{i:03d}.png": flat[i] for view in ("view1", "view2") for i in range(PAIRS)}


def _tar(files: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def _zip(files: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for name, data in files.items():
            z.writestr(name, data)
    return buf.getvalue()


def _box_in_image(x0: float, y0: float, w: float, h: float) -> list[float]:
    return [x0, y0, x0 + w, y0 + h]


# A box of at least MIN_BOX px a side that starts inside the smallest image.
_corner = st.floats(0, IMAGE_SIDE - MIN_BOX, allow_nan=False)
_side = st.floats(MIN_BOX, 2 * IMAGE_SIDE, allow_nan=False)
BOXES = st.builds(_box_in_image, _corner, _corner, _side, _side)

schemathesis.openapi.format("image-base64", st.sampled_from([base64.b64encode(b).decode() for b in PNGS + JPEGS]))
schemathesis.openapi.format("box", BOXES.map(lambda b: ",".join(f"{v:.2f}" for v in b)))
schemathesis.openapi.media_type("image/png", st.sampled_from(PNGS))
schemathesis.openapi.media_type("image/jpeg", st.sampled_from(JPEGS))
schemathesis.openapi.media_type("application/gzip", st.just(_bundle_archive()))
_PAIRS = _pairs()
schemathesis.openapi.media_type("application/x-tar", st.just(_tar(_PAIRS)))
schemathesis.openapi.media_type("application/zip", st.just(_zip(_PAIRS)))


def _inside(box: object) -> object:
    """A list of four numbers moved inside the smallest image (same values, folded into range);
    anything else (null, another length: what the schema itself refuses) left as it is."""
    if not (isinstance(box, list) and len(box) == 4
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in box)):
        return box
    x0, y0, w, h = (abs(float(v)) if np.isfinite(float(v)) else 0.0 for v in box)
    return _box_in_image(x0 % (IMAGE_SIDE - MIN_BOX), y0 % (IMAGE_SIDE - MIN_BOX),
                         MIN_BOX + w % IMAGE_SIDE, MIN_BOX + h % IMAGE_SIDE)


@schemathesis.hook
def before_call(context, case, kwargs) -> None:  # noqa: ANN001 (schemathesis' hook signature)
    if not context.operation or context.operation.path not in ("/v1/pose/json", "/v1/pose/batch"):
        return
    body = case.body
    pairs = body.get("pairs") if isinstance(body, dict) else None
    for pair in pairs if isinstance(pairs, list) else [body]:
        if isinstance(pair, dict):
            for key in ("box1", "box2"):
                if key in pair:
                    pair[key] = _inside(pair[key])
