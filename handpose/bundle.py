"""Model bundles: the hand-over object between the offline adapter and the online service
(DESIGN.md "Model bundle"). numpy only: the export, the engine, the service's registry and
the re-adaptation jobs all read bundles through this module.

A bundle is a folder:
    model.onnx      one dual-view graph (inputs view1, view2, mirrored; outputs per view and fused)
    checkpoint.pt   the torch checkpoint it came from (re-adaptation starts there)
    manifest.json   everything needed to use and trust the rest, `files` {name: sha256}
    check.json      optional figures added later (a job's label-free check), NOT hashed
Loading goes through `verify_bundle`, which refuses (BundleError) a bundle whose manifest is
malformed or of another schema version, or whose files are missing or changed. The registry
records `manifest_sha256` when it registers a bundle, so an edited manifest is caught too.

Schema versions: 2 adds `hand_presence` (required), the rule that turns a view's outputs into
the answer's `hand_found` / `quality`, measured at export (handpose/presence.py). Version 1
manifests (bundles written before it) still load: `Manifest.presence()` gives them
handpose.presence.FALLBACK, the shipped light model's rule.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from handpose.geometry import matrix_to_quaternion
from handpose.presence import FALLBACK, HandPresence

SCHEMA_VERSION: int = 2
SUPPORTED_SCHEMA_VERSIONS = (1, 2)  # 1: no hand_presence (loads with FALLBACK)
MANIFEST = "manifest.json"
CHECK = "check.json"
MODEL_FILE = "model.onnx"
CHECKPOINT_FILE = "checkpoint.pt"
PRECISIONS = ("fp32", "int8")
# Graph I/O names (the manifest records them; the engine checks the graph against it).
INPUTS = ("view1", "view2", "mirrored")
OUTPUTS = ("joints1", "confidence1", "peaks1", "joints2", "confidence2", "peaks2", "fused1", "fused2")
_ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
_REQUIRED = ("schema_version", "bundle_id", "created", "layout", "rotation", "rotation_quaternion",
             "reference_bone_mm", "input", "joint_names", "trunk", "precision", "inputs", "outputs",
             "provenance", "parity", "files")


class BundleError(ValueError):
    """A bundle that cannot be used; the message names the file and the reason."""

    def __init__(self, message: str, path: Path | None = None):
        super().__init__(message)
        self.path = path


def file_sha256(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def valid_bundle_id(bundle_id: str) -> bool:
    """Ids are folder names: letters, digits, '.', '_', '-', at most 128, no leading dot."""
    return isinstance(bundle_id, str) and bool(_ID_PATTERN.match(bundle_id))


@dataclass(frozen=True, eq=False)
class Manifest:
    """The contents of manifest.json. rotation (3, 3) maps view-1 camera coordinates to
    view 2 (x2 = R @ x1, rows J2 ≈ J1 @ R.T); rotation_quaternion is the same as (w, x, y, z).
    reference_bone_mm turns the graph's bone units into mm. files: {name: sha256} of every
    file of the bundle but manifest.json and check.json."""

    schema_version: int
    bundle_id: str
    created: str
    layout: str
    rotation: np.ndarray
    rotation_quaternion: tuple[float, float, float, float]
    reference_bone_mm: float
    intrinsics: dict | None
    input: dict
    joint_names: list[str]
    trunk: str
    precision: str
    inputs: list[str]
    outputs: list[str]
    provenance: dict
    parity: dict
    files: dict[str, str]
    model: str = MODEL_FILE
    checkpoint: str | None = CHECKPOINT_FILE
    hand_presence: dict | None = None  # schema 2: handpose.presence.HandPresence.to_manifest(); None in schema 1
    extra: dict = field(default_factory=dict)  # unknown keys of a newer writer, kept as read

    def presence(self) -> HandPresence:
        """The bundle's hand-presence rule; FALLBACK (source 'fallback') for a schema-1
        manifest, which has none."""
        if self.hand_presence is None:
            return FALLBACK
        return HandPresence.from_manifest(self.hand_presence)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (lists for arrays); from_dict(to_dict()) round-trips."""
        d = {"schema_version": int(self.schema_version), "bundle_id": self.bundle_id,
             "created": self.created, "layout": self.layout,
             "rotation": np.asarray(self.rotation, dtype=np.float64).tolist(),
             "rotation_quaternion": [float(v) for v in self.rotation_quaternion],
             "reference_bone_mm": float(self.reference_bone_mm), "intrinsics": self.intrinsics,
             "input": self.input, "joint_names": list(self.joint_names), "trunk": self.trunk,
             "precision": self.precision, "inputs": list(self.inputs), "outputs": list(self.outputs),
             "model": self.model, "checkpoint": self.checkpoint,
             "provenance": self.provenance, "parity": self.parity, "files": dict(self.files)}
        if self.hand_presence is not None:
            d["hand_presence"] = self.hand_presence
        return {**self.extra, **d}

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: Path | None = None) -> Manifest:
        """Build and check a Manifest from parsed JSON; BundleError names `source` and the field."""
        where = str(source) if source is not None else "manifest"

        def fail(reason: str) -> BundleError:
            return BundleError(f"{where}: {reason}", source)

        if not isinstance(d, dict):
            raise fail("expected a JSON object")
        if "schema_version" not in d:
            raise fail("missing field 'schema_version'")
        if d["schema_version"] not in SUPPORTED_SCHEMA_VERSIONS or isinstance(d["schema_version"], bool):
            raise fail(f"schema_version {d['schema_version']!r} is not supported (this reader knows "
                       f"{', '.join(map(str, SUPPORTED_SCHEMA_VERSIONS))}); re-export the bundle")
        missing = [k for k in _REQUIRED + (("hand_presence",) if d["schema_version"] >= 2 else ()) if k not in d]
        if missing:
            raise fail(f"missing field(s) {', '.join(missing)}")
        if not valid_bundle_id(d["bundle_id"]):
            raise fail(f"bundle_id {d['bundle_id']!r} is not a valid id (letters, digits, . _ -)")
        try:
            r = np.asarray(d["rotation"], dtype=np.float64)
        except (TypeError, ValueError):
            raise fail("rotation is not a 3x3 list of numbers") from None
        if r.shape != (3, 3) or not np.isfinite(r).all():
            raise fail(f"rotation must be 3x3 finite numbers, got shape {r.shape}")
        if np.abs(r @ r.T - np.eye(3)).max() > 1e-4 or abs(np.linalg.det(r) - 1.0) > 1e-4:
            raise fail("rotation is not a rotation matrix (R R^T != I or det != 1)")
        q = d["rotation_quaternion"]
        if not (isinstance(q, list) and len(q) == 4):
            raise fail("rotation_quaternion must be [w, x, y, z]")
        bone = d["reference_bone_mm"]
        if not isinstance(bone, (int, float)) or not math.isfinite(bone) or bone <= 0:
            raise fail(f"reference_bone_mm must be a positive number, got {bone!r}")
        if d["precision"] not in PRECISIONS:
            raise fail(f"precision must be one of {PRECISIONS}, got {d['precision']!r}")
        for key in ("inputs", "outputs", "joint_names"):
            if not (isinstance(d[key], list) and all(isinstance(v, str) for v in d[key])):
                raise fail(f"{key} must be a list of names")
        files = d["files"]
        if not (isinstance(files, dict) and all(isinstance(v, str) and len(v) == 64 for v in files.values())):
            raise fail("files must map file names to sha256 hex digests")
        model = d.get("model", MODEL_FILE)
        if model not in files:
            raise fail(f"the model file {model!r} is not listed in files")
        for name in files:
            if not isinstance(name, str) or Path(name).name != name or name in (MANIFEST, CHECK, "", ".", ".."):
                raise fail(f"files lists {name!r}, which is not a plain file name of the bundle")
        for key in ("intrinsics",):
            if d.get(key) is not None and not isinstance(d[key], dict):
                raise fail(f"{key} must be an object or null")
        for key in ("input", "provenance", "parity"):
            if not isinstance(d[key], dict):
                raise fail(f"{key} must be an object")
        presence = d.get("hand_presence") if d["schema_version"] >= 2 else None
        if presence is not None:
            try:
                HandPresence.from_manifest(presence)
            except ValueError as exc:
                raise fail(str(exc)) from None
        known = (set(_REQUIRED) | {"intrinsics", "model", "checkpoint"}
                 | ({"hand_presence"} if presence is not None else set()))
        return cls(schema_version=int(d["schema_version"]), bundle_id=d["bundle_id"], created=str(d["created"]),
                   layout=str(d["layout"]), rotation=r, rotation_quaternion=tuple(float(v) for v in q),
                   reference_bone_mm=float(bone), intrinsics=d.get("intrinsics"), input=d["input"],
                   joint_names=list(d["joint_names"]), trunk=str(d["trunk"]), precision=d["precision"],
                   inputs=list(d["inputs"]), outputs=list(d["outputs"]), provenance=d["provenance"],
                   parity=d["parity"], files=dict(files), model=model, checkpoint=d.get("checkpoint"),
                   hand_presence=presence, extra={k: v for k, v in d.items() if k not in known})


def rotation_fields(r: np.ndarray) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """(R as float64 (3, 3), its quaternion (w, x, y, z) with w >= 0) for a manifest."""
    r = np.asarray(r, dtype=np.float64)
    q = np.asarray(matrix_to_quaternion(r), dtype=np.float64)
    q = q if q[0] >= 0 else -q
    return r, (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def read_manifest(bundle_dir: str | Path) -> Manifest:
    """Parse and schema-check <bundle_dir>/manifest.json (files are not hashed: verify_bundle)."""
    path = Path(bundle_dir) / MANIFEST
    if not path.is_file():
        raise BundleError(f"{path}: missing (not a bundle folder)", path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{path}: not readable JSON ({exc})", path) from None
    return Manifest.from_dict(data, path)


def verify_bundle(bundle_dir: str | Path) -> Manifest:
    """read_manifest, then every listed file must exist and match its sha256. Raises
    BundleError naming the first bad file."""
    bundle_dir = Path(bundle_dir)
    manifest = read_manifest(bundle_dir)
    for name, digest in manifest.files.items():
        path = bundle_dir / name
        if not path.is_file():
            raise BundleError(f"{path}: missing (listed in {MANIFEST})", path)
        got = file_sha256(path)
        if got != digest:
            raise BundleError(f"{path}: sha256 {got[:12]}... does not match {MANIFEST} ({digest[:12]}...); "
                              "the file was changed or damaged, re-export the bundle", path)
    return manifest


def manifest_sha256(bundle_dir: str | Path) -> str:
    """SHA-256 of manifest.json's bytes: what a registry records to catch an edited manifest."""
    path = Path(bundle_dir) / MANIFEST
    if not path.is_file():
        raise BundleError(f"{path}: missing (not a bundle folder)", path)
    return file_sha256(path)


def json_safe(value: Any) -> Any:
    """NaN / inf -> None, recursively through dicts, lists and tuples, so the JSON written is
    standard (strict parsers, the manifest's readers, refuse NaN)."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def write_json_atomic(path: str | Path, data: Any) -> None:
    """Write JSON (indented, UTF-8) so that a reader sees the old file or the new one, never a
    torn one, and the new one survives a power cut once this returns: a temporary file beside
    `path`, flushed to disk, renamed over it, the folder flushed. The one writer of the JSON
    records (manifests, check.json, the registry's pointer and index, the kept pairs' crops)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(json.dumps(data, indent=2) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def write_check(bundle_dir: str | Path, figures: dict) -> None:
    """Store figures measured after export (a job's label-free check) as check.json, outside
    the hashed set: the bundle stays verifiable. Replaces an earlier check.json."""
    bundle_dir = Path(bundle_dir)
    if not (bundle_dir / MANIFEST).is_file():
        raise BundleError(f"{bundle_dir / MANIFEST}: missing (not a bundle folder)", bundle_dir / MANIFEST)
    write_json_atomic(bundle_dir / CHECK, figures)


def read_check(bundle_dir: str | Path) -> dict | None:
    """The figures of check.json, or None when there is none."""
    path = Path(bundle_dir) / CHECK
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{path}: not readable JSON ({exc})", path) from None
    if not isinstance(data, dict):
        raise BundleError(f"{path}: expected a JSON object", path)
    return data
