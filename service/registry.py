"""The bundle store on disk and the engine it makes active.

Data dir layout:
    bundles/<bundle_id>/   one verified bundle each (model.onnx, manifest.json, ...)
    active.json            {"active": id, "previous": id | null}: replaced atomically, the one
                           source of truth for what serves (previous: the rollback target)
    index.json             {id: {"added", "manifest_sha256"}}: when each arrived (retention
                           keeps the last N) and the manifest's own hash
    tmp/                   uploads being checked; never served from
A fresh data dir is seeded with the shipped bundles (models/bundles/). A new engine is loaded
(which verifies every hash) and warmed before it takes traffic; requests hold the engine they
started on, so a swap never moves one mid-flight.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import tarfile
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

from handpose.bundle import (
    MANIFEST,
    BundleError,
    Manifest,
    manifest_sha256,
    read_check,
    read_manifest,
    verify_bundle,
    write_json_atomic,
)
from handpose.clock import utc_now
from service.archives import extract_archive
from service.domain import DomainError
from service.engine import Engine, EngineOptions

log = logging.getLogger("service.registry")

POINTER = "active.json"
INDEX = "index.json"
DEFAULT = "DEFAULT"  # optional file in the shipped bundles folder naming the default id
BUNDLE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


class RegistryError(DomainError):
    """A refused bundle operation; `code` is machine-readable (errors.REGISTRY_STATUS)."""


@dataclass(frozen=True)
class Pointer:
    active: str | None
    previous: str | None


@dataclass(frozen=True)
class Entry:
    """One stored bundle: its manifest, its folder, when it arrived, the manifest's hash."""

    bundle_id: str
    path: Path
    manifest: Manifest
    added: str
    manifest_sha256: str


def check_bundle_id(bundle_id: str) -> str:
    if not BUNDLE_ID.match(bundle_id or ""):
        raise RegistryError("bundle_not_found", f"no bundle {bundle_id!r} (ids are letters, digits, '.', '_', '-')")
    return bundle_id


def write_archive(bundle_dir: Path, out: Path) -> None:
    """The bundle folder as a .tar.gz with one top folder named by its id (regular files only)."""
    with tarfile.open(out, mode="w:gz") as tar:
        for path in sorted(p for p in bundle_dir.rglob("*") if p.is_file() and not p.is_symlink()):
            info = tar.gettarinfo(str(path), arcname=f"{bundle_dir.name}/{path.relative_to(bundle_dir).as_posix()}")
            info.uid = info.gid = 0
            info.uname = info.gname = ""
            with open(path, "rb") as f:
                tar.addfile(info, f)


class Registry:
    """Bundles in `data_dir`, the active one loaded as `engine`. Changes are serialised by a
    lock and block (load, verify, copy): call them from a worker thread, not the event loop."""

    def __init__(self, data_dir: Path, shipped_dir: Path | None = None, keep: int = 5,
                 engine_options: EngineOptions | None = None, max_unpacked_bytes: int = 1 << 30,
                 max_archive_members: int = 64, warmup_batch: int = 1):
        self.data_dir, self.shipped_dir, self.keep = Path(data_dir), shipped_dir, keep
        self.engine_options, self.warmup_batch = engine_options, warmup_batch
        self.max_unpacked_bytes, self.max_archive_members = max_unpacked_bytes, max_archive_members
        self.bundles_dir, self.tmp_dir = self.data_dir / "bundles", self.data_dir / "tmp"
        self.engine: Engine | None = None  # read without the lock: a reference swap is atomic
        self.on_activate = None  # callable(bundle_id | None), e.g. the metrics' active gauge
        self._lock = threading.RLock()

    # ----- opening ---------------------------------------------------------------------
    def open(self) -> None:
        """Create the layout, seed a fresh store with the shipped bundles, and load the active
        bundle (or the newest one when no pointer exists). A bundle that fails to load leaves
        the service unready (503 no_active_bundle) rather than serving something else silently."""
        with self._lock:
            self.bundles_dir.mkdir(parents=True, exist_ok=True)
            shutil.rmtree(self.tmp_dir, ignore_errors=True)  # half-done uploads of a past run
            self.tmp_dir.mkdir(parents=True, exist_ok=True)
            fresh = not (self.data_dir / POINTER).exists() and not any(self.bundles_dir.iterdir())
            default = self._seed() if fresh else None
            self._reindex()
            pointer = self.pointer()
            target = pointer.active or default or self._newest()
            if target is None:
                log.warning("no bundle in %s: not ready until one is uploaded and activated", self.bundles_dir)
                return
            try:
                self._load_active(target, previous=pointer.previous if pointer.active else None)
            except (BundleError, RegistryError, OSError) as exc:
                log.error("active bundle %s does not load (%s): not ready", target, exc)

    def _seed(self) -> str | None:
        shipped = self.shipped_dir
        if shipped is None or not shipped.is_dir():
            return None
        found = sorted(p for p in shipped.iterdir() if (p / MANIFEST).is_file())
        for src in found:
            shutil.copytree(src, self.bundles_dir / src.name)
            log.info("seeded %s with the shipped bundle %s", self.bundles_dir, src.name)
        default_file = shipped / DEFAULT
        if default_file.is_file():
            return default_file.read_text().strip()
        return found[-1].name if len(found) == 1 else None

    def _reindex(self) -> None:
        index = self._index()
        changed = False
        for path in sorted(self.bundles_dir.iterdir()):
            if path.is_dir() and path.name not in index and (path / MANIFEST).is_file():
                index[path.name] = {"added": utc_now(), "manifest_sha256": manifest_sha256(path)}
                changed = True
        for gone in [k for k in index if not (self.bundles_dir / k).is_dir()]:
            del index[gone]
            changed = True
        if changed:
            write_json_atomic(self.data_dir / INDEX, index)

    def _index(self) -> dict:
        path = self.data_dir / INDEX
        return json.loads(path.read_text()) if path.is_file() else {}

    def _newest(self) -> str | None:
        index = self._index()
        return max(index, key=lambda k: (index[k]["added"], k)) if index else None

    # ----- reading ---------------------------------------------------------------------
    def pointer(self) -> Pointer:
        path = self.data_dir / POINTER
        if not path.is_file():
            return Pointer(None, None)
        data = json.loads(path.read_text())
        return Pointer(data.get("active"), data.get("previous"))

    def ids(self) -> list[str]:
        """Stored bundle ids, oldest arrival first."""
        index = self._index()
        return sorted(index, key=lambda k: (index[k]["added"], k))

    def entry(self, bundle_id: str) -> Entry:
        check_bundle_id(bundle_id)
        path = self.bundles_dir / bundle_id
        record = self._index().get(bundle_id)
        if record is None or not path.is_dir():
            raise RegistryError("bundle_not_found", f"no bundle {bundle_id!r} in the store")
        return Entry(bundle_id, path, read_manifest(path), record["added"], record["manifest_sha256"])

    def check(self, bundle_id: str) -> dict | None:
        return read_check(self.entry(bundle_id).path)

    def archive(self, bundle_id: str) -> Path:
        """A fresh .tar.gz of the bundle under tmp/ (the caller deletes it after sending)."""
        entry = self.entry(bundle_id)
        fd, name = tempfile.mkstemp(dir=self.tmp_dir, prefix=f"{bundle_id}.", suffix=".tar.gz")
        os.close(fd)
        write_archive(entry.path, Path(name))
        return Path(name)

    # ----- changing --------------------------------------------------------------------
    def add_archive(self, archive: Path) -> Entry:
        """Unpack an uploaded archive safely (service.archives: ArchiveError), verify it (schema
        and every hash) and store it. A bundle that fails is refused and nothing stored changes."""
        work = Path(tempfile.mkdtemp(dir=self.tmp_dir, prefix="upload."))
        try:
            unpacked = work / "bundle"
            unpacked.mkdir()
            extract_archive(archive, unpacked, self.max_unpacked_bytes, self.max_archive_members, strip_top=True)
            return self._store(unpacked)
        finally:
            shutil.rmtree(work, ignore_errors=True)

    def add_bundle_dir(self, bundle_dir: Path) -> Entry:
        """Copy a bundle folder on this machine (e.g. a finished job's export) into the store,
        verified as an upload is; the source is left as it was."""
        work = Path(tempfile.mkdtemp(dir=self.tmp_dir, prefix="add."))
        try:
            copy = work / "bundle"
            shutil.copytree(bundle_dir, copy, symlinks=True)
            if any(p.is_symlink() for p in copy.rglob("*")):
                raise RegistryError("archive_unsafe", f"{bundle_dir}: holds links; a bundle is plain files")
            return self._store(copy)
        finally:
            shutil.rmtree(work, ignore_errors=True)

    def _store(self, unpacked: Path) -> Entry:
        """Verify a bundle folder under tmp/ and rename it into bundles/<id>/ (same file
        system: the rename is atomic, so a half-stored bundle never appears under its id)."""
        if not (unpacked / MANIFEST).is_file():
            raise RegistryError("bundle_invalid", f"no {MANIFEST} (a bundle folder holds it at its top)")
        try:
            manifest = verify_bundle(unpacked)
        except BundleError as exc:
            # Name the file inside the bundle, not this server's scratch folder.
            raise RegistryError("bundle_invalid", str(exc).replace(f"{unpacked}{os.sep}", "")) from exc
        bundle_id = manifest.bundle_id
        if not BUNDLE_ID.match(bundle_id):
            raise RegistryError("bundle_invalid", f"{MANIFEST}: bundle_id {bundle_id!r} is not a safe folder name")
        with self._lock:
            target = self.bundles_dir / bundle_id
            if target.exists():
                raise RegistryError("bundle_exists", f"bundle {bundle_id!r} is already stored (delete it first)")
            os.rename(unpacked, target)
            index = self._index()
            index[bundle_id] = {"added": utc_now(), "manifest_sha256": manifest_sha256(target)}
            write_json_atomic(self.data_dir / INDEX, index)
            self._prune(keep_also={bundle_id})
            return self.entry(bundle_id)

    def activate(self, bundle_id: str) -> Pointer:
        """Load (verifying every hash) and warm the bundle, then make it serve; the one it
        replaces becomes the rollback target."""
        with self._lock:
            self.entry(bundle_id)
            current = self.pointer().active
            if bundle_id == current and self.engine is not None:
                return self.pointer()
            self._load_active(bundle_id, previous=current)
            self._prune()
            return self.pointer()

    def rollback(self) -> Pointer:
        """Serve the previous bundle again (the current one becomes previous)."""
        with self._lock:
            pointer = self.pointer()
            if pointer.previous is None or not (self.bundles_dir / pointer.previous).is_dir():
                raise RegistryError("no_previous_bundle", "there is no previous bundle to roll back to")
            self._load_active(pointer.previous, previous=pointer.active)
            return self.pointer()

    def delete(self, bundle_id: str) -> None:
        """Remove a stored bundle; never the active one."""
        with self._lock:
            self.entry(bundle_id)
            pointer = self.pointer()
            if bundle_id == pointer.active:
                raise RegistryError("bundle_active", f"bundle {bundle_id!r} is active; activate another first")
            self._remove(bundle_id)
            if bundle_id == pointer.previous:
                write_json_atomic(self.data_dir / POINTER, {"active": pointer.active, "previous": None})

    def _remove(self, bundle_id: str) -> None:
        index = self._index()
        index.pop(bundle_id, None)
        write_json_atomic(self.data_dir / INDEX, index)
        # Rename first so a crash mid-delete never leaves a half bundle under its own name.
        doomed = self.tmp_dir / f"delete.{bundle_id}.{os.getpid()}"
        os.rename(self.bundles_dir / bundle_id, doomed)
        shutil.rmtree(doomed, ignore_errors=True)

    def _prune(self, keep_also: set[str] = frozenset()) -> None:
        """Retention: keep the last `keep` arrivals, the active and the previous always."""
        pointer = self.pointer()
        protected = {pointer.active, pointer.previous, *keep_also}
        ids = self.ids()
        for bundle_id in ids:
            if len(self.ids()) <= self.keep:
                break
            if bundle_id not in protected:
                log.info("retention: removing bundle %s (keeping the last %d)", bundle_id, self.keep)
                self._remove(bundle_id)

    def _load_active(self, bundle_id: str, previous: str | None) -> None:
        entry = self.entry(bundle_id)
        if entry.manifest.bundle_id != bundle_id:
            raise RegistryError("bundle_invalid",
                                f"bundle folder {bundle_id!r} holds a manifest of {entry.manifest.bundle_id!r}")
        if manifest_sha256(entry.path) != entry.manifest_sha256:
            raise RegistryError("bundle_invalid",
                                f"bundle {bundle_id!r}: {MANIFEST} changed since it was stored; refused")
        engine = Engine.load(entry.path, self.engine_options)
        engine.warmup()
        if self.warmup_batch > 1:  # ORT sizes its buffers on first use of a batch shape
            engine.warmup(self.warmup_batch)
        # Pointer first: if the process dies now, it restarts on the bundle it was told to serve.
        write_json_atomic(self.data_dir / POINTER, {"active": bundle_id, "previous": previous})
        self.engine = engine
        log.info("active bundle: %s (previous: %s)", bundle_id, previous)
        if self.on_activate is not None:
            self.on_activate(bundle_id)
