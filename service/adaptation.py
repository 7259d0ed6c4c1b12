"""The service's side of re-adaptation (torch-free): taking in pairs (an uploaded archive, the
recently kept request pairs, or a named data set), creating jobs, handing them to a runner,
activating what a job produced, the registered layout, the recent-pairs store and the
layout-change alarm fed from answered requests.

Folders under the data folder: jobs.sqlite (the store), jobs/<id>/pairs (the job's pairs,
view1/ view2/ [crops.json]), jobs/<id>/work (adaptation state, worker.log), jobs/<id>/out
(the bundle the worker exported; copied into the registry when the job is done), recent/
(kept request pairs), datasets/<name> (folders of pairs put there by an operator),
layout.json (the registered layout).
"""

from __future__ import annotations

import json
import logging
import os
import queue
import re
import shutil
import tarfile
import tempfile
import threading
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from handpose.bundle import read_manifest
import jobstore as J
from service.alarm import AlarmConfig, LayoutAlarm
from jobstore import Job, JobStore, validate_settings
from service.runners import Runner, make_runner

log = logging.getLogger("service.jobs")
MiB = 1024 * 1024
_IMAGE_EXT = {".png", ".jpg", ".jpeg", ".bmp"}
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


class JobSettings(BaseSettings):
    """Re-adaptation settings (env prefix S2DHAND_, like the service's own)."""

    model_config = SettingsConfigDict(env_prefix="S2DHAND_", frozen=True, extra="ignore")

    runner: str = Field("local", description="local (worker subprocess), queue (separate workers) or ray")
    ray_address: str | None = Field(None, description="Ray dashboard address for runner=ray, e.g. http://127.0.0.1:8265")
    cancel_deadline_s: float = Field(10.0, gt=0, description="SIGTERM, then SIGKILL after this many seconds")
    resume_interrupted: bool = Field(True, description="on start, re-queue jobs a dead worker left interrupted (else fail them)")
    min_pairs: int = Field(16, ge=2, description="fewest usable pairs a job accepts")
    max_pairs_bytes: int = Field(512 * MiB, ge=1, description="largest pairs archive, packed and unpacked")
    max_pairs_members: int = Field(20000, ge=2, description="most entries in a pairs archive")
    keep_recent: int = Field(0, ge=0, description="keep the last N request pairs for source=recent (0: off)")
    keep_recent_bytes: int = Field(256 * MiB, ge=1, description="bytes the kept request pairs may use")
    alarm_window: int = Field(40, ge=5, description="confident requests per alarm statistic")
    alarm_readapt: bool = Field(False, description="start a job on the recent pairs when the alarm fires")
    poll_s: float = Field(1.0, gt=0, description="how often finished jobs are looked for")


class IntakeError(Exception):
    """A refused job request: HTTP status, code, one-line message, field."""

    def __init__(self, status: int, code: str, message: str, field: str | None = None):
        super().__init__(message)
        self.status, self.code, self.message, self.field = status, code, message, field


# --------------------------------------------------------------------------- pairs intake

def _safe_parts(name: str) -> tuple[str, ...]:
    if name.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", name) or "\\" in name:
        raise IntakeError(400, "archive_unsafe", f"archive entry {name!r} is an absolute path", "pairs")
    parts = tuple(p for p in PurePosixPath(name).parts if p not in ("", "."))
    if ".." in parts:
        raise IntakeError(400, "archive_unsafe", f"archive entry {name!r} leaves its folder ('..')", "pairs")
    return parts


def unpack_pairs(archive: Path, dest: Path, max_bytes: int, max_members: int) -> None:
    """Unpack a .tar (any compression) or .zip of pairs into the empty folder `dest`. Refused
    (IntakeError, nothing kept): not an archive, corrupt, an entry that is absolute, has '..'
    or is a link/device, more than max_members entries, more than max_bytes unpacked (counted
    as written, not as headers claim)."""
    written = 0

    def copy(src, target: Path) -> None:
        nonlocal written
        target.parent.mkdir(parents=True, exist_ok=True)
        with src, open(target, "wb") as out:
            while chunk := src.read(1 << 20):
                written += len(chunk)
                if written > max_bytes:
                    raise IntakeError(413, "archive_too_large", f"pairs archive unpacks to more than {max_bytes} bytes", "pairs")
                out.write(chunk)

    try:
        if zipfile.is_zipfile(archive):
            with zipfile.ZipFile(archive) as z:
                infos = z.infolist()
                if len(infos) > max_members:
                    raise IntakeError(400, "archive_invalid", f"pairs archive has more than {max_members} entries", "pairs")
                for info in infos:
                    parts = _safe_parts(info.filename)
                    if (info.external_attr >> 16) & 0o170000 == 0o120000:
                        raise IntakeError(400, "archive_unsafe", f"archive entry {info.filename!r} is a link", "pairs")
                    if info.is_dir() or not parts:
                        continue
                    copy(z.open(info), dest.joinpath(*parts))
            return
        with tarfile.open(archive, mode="r:*") as tar:
            count = 0
            for member in tar:
                count += 1
                if count > max_members:
                    raise IntakeError(400, "archive_invalid", f"pairs archive has more than {max_members} entries", "pairs")
                parts = _safe_parts(member.name)
                if member.issym() or member.islnk():
                    raise IntakeError(400, "archive_unsafe", f"archive entry {member.name!r} is a link", "pairs")
                if member.isdir() or not parts:
                    continue
                if not member.isfile():
                    raise IntakeError(400, "archive_unsafe", f"archive entry {member.name!r} is not a file", "pairs")
                copy(tar.extractfile(member), dest.joinpath(*parts))
    except IntakeError:
        raise
    except (tarfile.TarError, zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        raise IntakeError(400, "archive_invalid", f"pairs: not a readable .tar or .zip archive ({exc})", "pairs") from exc


def find_pairs_root(folder: Path) -> Path:
    """The folder holding view1/ and view2/: `folder` itself or its single subfolder."""
    if (folder / "view1").is_dir() and (folder / "view2").is_dir():
        return folder
    subs = [p for p in folder.iterdir() if p.is_dir()]
    if len(subs) == 1 and (subs[0] / "view1").is_dir() and (subs[0] / "view2").is_dir():
        return subs[0]
    raise IntakeError(422, "pairs_layout", "pairs need view1/ and view2/ folders of images with matching names", "pairs")


@dataclass(frozen=True)
class PairCount:
    usable: int
    unpaired: int
    undecodable: int


def count_pairs(root: Path) -> PairCount:
    """Pairs by matching file stem in view1/ and view2/, each image decoded once (OpenCV):
    usable, unpaired (a name in one view only), undecodable (either view unreadable)."""
    import cv2

    def images(d: Path) -> dict[str, Path]:
        return {p.stem: p for p in d.iterdir() if p.is_file() and p.suffix.lower() in _IMAGE_EXT}

    v1, v2 = images(root / "view1"), images(root / "view2")
    both = sorted(set(v1) & set(v2))
    bad = sum(1 for n in both if any(cv2.imread(str(p), cv2.IMREAD_UNCHANGED) is None for p in (v1[n], v2[n])))
    return PairCount(len(both) - bad, len(set(v1) ^ set(v2)), bad)


# --------------------------------------------------------------------------- recent pairs

class RecentPairs:
    """The last N answered request pairs as crops (PNG) with their crop transforms (full image
    -> crop px), a folder of pairs in the adapter's format: view1/, view2/, crops.json.
    Bounded by count and bytes; the oldest go first. One writer (the observer thread)."""

    def __init__(self, folder: Path, keep: int, max_bytes: int):
        self.folder, self.keep, self.max_bytes = Path(folder), keep, max_bytes
        (self.folder / "view1").mkdir(parents=True, exist_ok=True)
        (self.folder / "view2").mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        path = self.folder / "crops.json"
        self._crops: dict[str, dict] = json.loads(path.read_text()) if path.is_file() else {}
        self._seq = max((int(n) for n in self._crops), default=0)

    def add(self, crop1: np.ndarray, crop2: np.ndarray, affine1: np.ndarray, affine2: np.ndarray) -> None:
        """One pair: crops (S, S, 3) uint8 RGB, affines (2, 3) full -> crop px."""
        import cv2

        with self._lock:
            self._seq += 1
            name = f"{self._seq:09d}"
            for v, crop in (("view1", crop1), ("view2", crop2)):
                cv2.imwrite(str(self.folder / v / f"{name}.png"), cv2.cvtColor(np.ascontiguousarray(crop), cv2.COLOR_RGB2BGR))
            self._crops[name] = {"view1": np.asarray(affine1).tolist(), "view2": np.asarray(affine2).tolist()}
            self._trim()
            _write_json(self.folder / "crops.json", self._crops)

    def _trim(self) -> None:
        names = sorted(self._crops)
        sizes = {n: sum((self.folder / v / f"{n}.png").stat().st_size for v in ("view1", "view2")
                        if (self.folder / v / f"{n}.png").exists()) for n in names}
        total = sum(sizes.values())
        while names and (len(names) > self.keep or total > self.max_bytes):
            n = names.pop(0)
            total -= sizes[n]
            for v in ("view1", "view2"):
                (self.folder / v / f"{n}.png").unlink(missing_ok=True)
            del self._crops[n]

    def __len__(self) -> int:
        return len(self._crops)

    def snapshot(self, dest: Path) -> None:
        """Copy the kept pairs (as they are now) into `dest`, a folder of pairs."""
        with self._lock:
            for v in ("view1", "view2"):
                (dest / v).mkdir(parents=True, exist_ok=True)
                for n in self._crops:
                    shutil.copyfile(self.folder / v / f"{n}.png", dest / v / f"{n}.png")
            _write_json(dest / "crops.json", self._crops)


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data))
    os.replace(tmp, path)


# --------------------------------------------------------------------------- layout

# Focal lengths a camera has, px (and the bound of the matrix's other numbers).
K_FOCAL_PX = (1.0, 1e6)


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def parse_layout(body: dict) -> dict:
    """PUT /v1/layout's body checked: {"name": str, "intrinsics": null | {"K1": 3x3, "K2": 3x3,
    "image_size1": [w, h], "image_size2": [w, h]}}."""
    name = body.get("name")
    if not isinstance(name, str) or not _NAME.match(name):
        raise IntakeError(422, "invalid_layout", "name: letters, digits, '.', '_', '-' (at most 128)", "name")
    intr = body.get("intrinsics")
    if intr is not None:
        if not isinstance(intr, dict):
            raise IntakeError(422, "invalid_intrinsics", "intrinsics: an object {K1, K2, image_size1, image_size2}", "intrinsics")
        out = {}
        for k in ("K1", "K2"):
            rows = intr.get(k)
            # JSON numbers only: numpy would take true or "1" as 1.0, which the schema refuses.
            if not (isinstance(rows, list) and all(isinstance(r, list) and all(_is_number(x) for x in r) for r in rows)):
                raise IntakeError(422, "invalid_intrinsics", f"intrinsics.{k}: a 3x3 list of numbers", f"intrinsics.{k}")
            m = np.asarray(rows, dtype=np.float64) if len({len(r) for r in rows}) == 1 else np.zeros((0,))
            # A pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], its numbers in a camera's
            # range: the layout alarm's epipolar check inverts it (det fx * fy) and stays finite.
            if (m.shape != (3, 3) or not np.isfinite(m).all() or m[1, 0] != 0 or not (m[2] == (0, 0, 1)).all()
                    or not (K_FOCAL_PX[0] <= m[0, 0] <= K_FOCAL_PX[1] and K_FOCAL_PX[0] <= m[1, 1] <= K_FOCAL_PX[1])
                    or np.abs(m[:2]).max() > K_FOCAL_PX[1]):
                raise IntakeError(422, "invalid_intrinsics", f"intrinsics.{k}: a 3x3 pinhole matrix [[fx, s, cx], "
                                  f"[0, fy, cy], [0, 0, 1]] px, focal lengths {K_FOCAL_PX[0]:g} to {K_FOCAL_PX[1]:g}, "
                                  f"|s|, |cx|, |cy| at most {K_FOCAL_PX[1]:g}", f"intrinsics.{k}")
            out[k] = m.tolist()
        for k in ("image_size1", "image_size2"):
            v = intr.get(k)
            if v is not None:
                if not (isinstance(v, list) and len(v) == 2
                        and all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in v)):
                    raise IntakeError(422, "invalid_intrinsics", f"intrinsics.{k}: [width, height] px", f"intrinsics.{k}")
                out[k] = v
        intr = out
    return {"name": name, "intrinsics": intr}


# --------------------------------------------------------------------------- the domain layer

class Adaptations:
    """Jobs of one service: create (with intake), list, cancel, and the background work:
    recovery at start, handing queued jobs to the runner, activating done ones."""

    def __init__(self, data_dir: Path, registry, settings: JobSettings | None = None):
        self.settings = settings or JobSettings()
        self.data_dir = Path(data_dir)
        self.registry = registry
        self.store = JobStore(self.data_dir / "jobs.sqlite")
        self.runner: Runner | None = None
        self.recent = (RecentPairs(self.data_dir / "recent", self.settings.keep_recent, self.settings.keep_recent_bytes)
                       if self.settings.keep_recent else None)
        self.alarm: LayoutAlarm | None = None
        self._alarm_for: str | None = None
        self._observed: queue.Queue = queue.Queue(maxsize=256)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()

    # ----- lifecycle ---------------------------------------------------------------------
    def start(self) -> None:
        """Recover jobs a dead worker left, start the runner and the background threads."""
        self.runner = make_runner(self.settings.runner, self.store, self.settings.ray_address,
                                  self.settings.cancel_deadline_s)
        touched = self.store.recover(resume=self.settings.resume_interrupted)
        if touched:
            log.info("jobs recovered after a restart: %s", touched)
        if self.settings.runner != "queue":  # queued jobs belong to nobody after a restart
            for job in self.store.list(limit=1000):
                if job.state == J.QUEUED:
                    self._submit(job)
        for target, name in ((self._supervise, "jobs-supervisor"), (self._observe_loop, "layout-observer")):
            t = threading.Thread(target=target, daemon=True, name=name)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5)
        if self.runner is not None:
            self.runner.close()

    def attach_metrics(self, registry) -> None:
        """Gauges on a prometheus CollectorRegistry: whether the layout looks changed, the
        alarm's statistics, live jobs."""
        from prometheus_client import Gauge

        def stat(key: str):
            return lambda: float(self.alarm_status().get(key) or 0.0)

        Gauge("s2dhand_layout_changed", "1 when the layout-change alarm is raised",
              registry=registry).set_function(lambda: float(bool(self.alarm_status().get("changed"))))
        Gauge("s2dhand_layout_rotation_shift_deg", "alarm, 3D route: shift of the recent window's mean rotation",
              registry=registry).set_function(stat("rotation_shift_deg"))
        Gauge("s2dhand_layout_epipolar_px", "alarm, 2D route: recent median epipolar error (0 without intrinsics)",
              registry=registry).set_function(stat("epipolar_px"))
        Gauge("s2dhand_adaptation_jobs_live", "adaptation jobs queued, running, exporting, checking or interrupted",
              registry=registry).set_function(lambda: float(sum(j.live for j in self.store.list(limit=1000))))

    # ----- layout ------------------------------------------------------------------------
    def layout(self) -> dict:
        path = self.data_dir / "layout.json"
        if path.is_file():
            return json.loads(path.read_text())
        engine = getattr(self.registry, "engine", None)
        return {"name": engine.manifest.layout if engine else None, "intrinsics": None}

    def set_layout(self, body: dict) -> dict:
        layout = parse_layout(body)
        _write_json(self.data_dir / "layout.json", layout)
        with self._lock:
            self._alarm_for = None  # the alarm starts over with the new figures
        return layout

    # ----- jobs --------------------------------------------------------------------------
    def create(self, layout: str | None, source: dict, settings: Any, archive: Path | None = None,
               activate: bool = True) -> Job:
        """A queued job (handed to the runner). source: {"kind": "upload"} with `archive`,
        {"kind": "recent"} or {"kind": "dataset", "name": NAME}. IntakeError when refused;
        nothing is kept then."""
        cfg = self.settings
        layout = layout or self.layout().get("name")
        if not isinstance(layout, str) or not _NAME.match(layout):
            raise IntakeError(422, "invalid_layout", "layout: the new layout's name (letters, digits, '.', '_', '-')", "layout")
        try:
            settings = validate_settings(settings)
        except J.SettingsError as exc:
            raise IntakeError(422, exc.code, str(exc), exc.field) from None
        busy = [j for j in self.store.list(limit=1000, layout=layout) if j.live]
        if busy:  # checked again, atomically, by the store
            raise IntakeError(409, "layout_busy", f"layout {layout!r} already has a live job {busy[0].id}", "layout")
        engine = getattr(self.registry, "engine", None)
        if engine is None:
            raise IntakeError(503, "no_active_bundle", "no bundle is active to adapt from")
        job_id = os.urandom(6).hex()
        job_dir = self.data_dir / "jobs" / job_id
        pairs = job_dir / "pairs"
        try:
            job_dir.mkdir(parents=True)
            kind = source.get("kind")
            if kind == "upload":
                if archive is None:
                    raise IntakeError(422, "field_missing", "pairs: the archive of pairs is missing", "pairs")
                unpacked = job_dir / "unpacked"
                unpacked.mkdir()
                unpack_pairs(archive, unpacked, cfg.max_pairs_bytes, cfg.max_pairs_members)
                os.rename(find_pairs_root(unpacked), pairs)
                shutil.rmtree(unpacked, ignore_errors=True)
            elif kind == "recent":
                if self.recent is None or not len(self.recent):
                    raise IntakeError(409, "no_recent_pairs", "no request pairs are kept (set S2DHAND_KEEP_RECENT)", "source")
                self.recent.snapshot(pairs)
            elif kind == "dataset":
                name = source.get("name")
                base = (self.data_dir / "datasets").resolve()
                if not isinstance(name, str) or not name or "\x00" in name:
                    raise IntakeError(422, "invalid_dataset", "name: a folder under the data folder's datasets/", "name")
                target = (base / name).resolve()
                if base not in target.parents:
                    raise IntakeError(400, "path_outside_data", f"dataset {name!r} would leave {base}", "name")
                if not target.is_dir():
                    raise IntakeError(404, "dataset_not_found", f"no dataset {name!r} under datasets/", "name")
                shutil.copytree(find_pairs_root(target), pairs)
            else:
                raise IntakeError(422, "invalid_source", "source: 'recent', 'dataset' (with name) or an uploaded archive", "source")
            count = count_pairs(pairs)
            if count.usable < cfg.min_pairs:
                raise IntakeError(422, "too_few_pairs",
                                  f"{count.usable} usable pairs ({count.unpaired} unpaired and {count.undecodable} "
                                  f"undecodable files skipped), at least {cfg.min_pairs} needed", "pairs")
            # A job accepted is a job that can run: its own batch_size against the pairs it adapts on.
            refusal = J.batch_refusal(settings, J.adaptation_pairs(count.usable, settings), count.usable)
            if refusal:
                raise IntakeError(422, "invalid_settings", refusal, "settings.batch_size")
            layout_info = self.layout()
            intr = layout_info.get("intrinsics") if layout_info.get("name") == layout else None
            spec = {"layout": layout, "source": {**source, "pairs": count.usable, "skipped_unpaired": count.unpaired,
                                                 "skipped_undecodable": count.undecodable},
                    "pairs_dir": str(pairs.resolve()), "work_dir": str((job_dir / "work").resolve()),
                    "bundles_dir": str((job_dir / "out").resolve()), "base_bundle_id": engine.bundle_id,
                    "base_bundle_dir": str(Path(engine.bundle_dir).resolve()), "settings": settings,
                    "intrinsics": intr, "min_pairs": cfg.min_pairs, "activate": bool(activate)}
            try:
                job = self.store.create(layout, spec, job_id=job_id)
            except J.LayoutBusy as exc:
                raise IntakeError(409, exc.code, str(exc), "layout") from None
        except BaseException:
            shutil.rmtree(job_dir, ignore_errors=True)
            raise
        self._submit(job)
        return self.store.get(job.id)

    def _submit(self, job: Job) -> None:
        try:
            self.runner.submit(job)
        except Exception as exc:  # the runner could not start it: the job says why
            log.error("runner could not start job %s: %s", job.id, exc)
            self.store.transition(job.id, J.FAILED, error=f"runner_error: {exc}")

    def cancel(self, job_id: str) -> Job:
        job = self.store.request_cancel(job_id)
        if job.state in J.WORKING or job.state == J.QUEUED:
            threading.Thread(target=self.runner.cancel, args=(job,), daemon=True).start()
        return self.store.get(job_id)

    # ----- background --------------------------------------------------------------------
    def _supervise(self) -> None:
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception:
                log.exception("jobs supervisor")
            self._stop.wait(self.settings.poll_s)

    def tick(self) -> None:
        """One round: activate the bundles of jobs that ended ``done`` (and asked for it)."""
        for job in self.store.list(limit=200):
            if job.state == J.DONE and job.spec.get("activate") and "activated" not in job.result:
                self._activate(job)

    def _activate(self, job: Job) -> None:
        from service.registry import write_archive

        bundle_id = job.result["bundle_id"]
        src = Path(job.spec["bundles_dir"]) / bundle_id
        try:
            if bundle_id not in self.registry.ids():
                archive = Path(tempfile.mkstemp(dir=self.registry.tmp_dir, suffix=".tar.gz")[1])
                try:
                    write_archive(src, archive)
                    self.registry.add_archive(archive)
                finally:
                    archive.unlink(missing_ok=True)
            self.registry.activate(bundle_id)
            self.store.set_result(job.id, activated=True, activated_at=J.now_iso())
            log.info("job %s: bundle %s active", job.id, bundle_id)
        except Exception as exc:
            self.store.set_result(job.id, activated=False, activation_error=str(exc))
            log.error("job %s: bundle %s could not be activated: %s", job.id, bundle_id, exc)

    # ----- requests -> alarm and recent pairs ---------------------------------------------
    def observe(self, pair, out) -> None:
        """Called for each answered pair (engine PairInput, PairOutput): queued for the
        observer thread, so a request never waits for it; dropped when that queue is full."""
        try:
            self._observed.put_nowait((pair, out))
        except queue.Full:
            pass

    def _observe_loop(self) -> None:
        while not self._stop.is_set():
            try:
                pair, out = self._observed.get(timeout=0.5)
            except queue.Empty:
                continue
            try:
                self._observe_one(pair, out)
            except Exception:
                log.exception("layout observer")

    def _observe_one(self, pair, out) -> None:
        alarm = self._current_alarm(out.bundle_id)
        if alarm is not None:
            was = alarm.changed
            alarm.observe(out.view1.joints_mm, out.view2.joints_mm, out.view1.confidence, out.view2.confidence,
                          out.view1.uv, out.view2.uv)
            if alarm.changed and not was:
                log.warning("layout looks changed (route %s) since request %s", alarm.route, alarm.since_request)
                if self.settings.alarm_readapt and self.recent is not None:
                    try:
                        self.create(None, {"kind": "recent", "reason": "alarm"}, {})
                    except IntakeError as exc:
                        log.warning("alarm: no re-adaptation started (%s)", exc.message)
        if self.recent is not None:
            from handpose.crop import crop_image

            crop1, a1 = crop_image(_rgb(pair.image1), out.view1.box)
            crop2, a2 = crop_image(_rgb(pair.image2), out.view2.box)
            self.recent.add(crop1, crop2, a1, a2)

    def _current_alarm(self, bundle_id: str) -> LayoutAlarm | None:
        with self._lock:
            if self._alarm_for != bundle_id or self.alarm is None:
                bundle_dir = Path(self.registry.bundles_dir) / bundle_id
                manifest = read_manifest(bundle_dir)
                intr = self.layout().get("intrinsics") or manifest.intrinsics
                k = None
                if intr and "K1" in intr and "K2" in intr:
                    k = (np.asarray(intr["K1"], float), np.asarray(intr["K2"], float))
                self.alarm = LayoutAlarm(manifest.rotation, AlarmConfig(window=self.settings.alarm_window), k)
                self._alarm_for = bundle_id
            return self.alarm

    def alarm_status(self) -> dict:
        with self._lock:
            alarm = self.alarm
        status = alarm.status() if alarm is not None else {"changed": False, "requests": 0, "reference_ready": False}
        return {**status, "bundle_id": self._alarm_for}


def _rgb(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    return np.repeat(image[..., None], 3, -1) if image.ndim == 2 else image
