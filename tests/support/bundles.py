"""Bundles for the store tests: a variant of the shipped bundle (another id, a scaled reference
bone, optionally a tampered model) as a .tar.gz, and its upload over HTTP."""

import io
import json
import shutil
import tarfile
from pathlib import Path

from handpose.bundle import MANIFEST
from tests.support.jobs import shipped_bundle
from tests.support.server import ADMIN_TOKEN


def variant(tmp: Path, bundle_id: str, bone_factor: float = 2.0, tamper: bool = False) -> bytes:
    """The shipped bundle under another id, its reference bone scaled (so its joints in mm are
    bone_factor times the shipped one's: an answer shows which bundle computed it)."""
    src = shipped_bundle()
    folder = tmp / bundle_id
    shutil.rmtree(folder, ignore_errors=True)
    shutil.copytree(src, folder)
    manifest = json.loads((folder / MANIFEST).read_text())
    manifest["bundle_id"] = bundle_id
    manifest["reference_bone_mm"] = manifest["reference_bone_mm"] * bone_factor
    (folder / MANIFEST).write_text(json.dumps(manifest, indent=1))
    if tamper:
        model = folder / manifest.get("model", "model.onnx")
        data = bytearray(model.read_bytes())
        data[len(data) // 2] ^= 0xFF
        model.write_bytes(bytes(data))
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        tar.add(folder, arcname=bundle_id)
    return buf.getvalue()


def upload(c, data: bytes, token: str = ADMIN_TOKEN, **params):
    return c.post("/v1/bundles", content=data, params=params,
                  headers={"Authorization": f"Bearer {token}", "Content-Type": "application/gzip"})
