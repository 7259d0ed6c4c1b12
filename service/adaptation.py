"""The service's side of re-adaptation (torch-free): creating jobs (their pairs taken in by
service.intake), handing them to a runner, activating what a job produced, the registered
layout (service.layout), and the layout-change alarm and the kept recent pairs
(service.recent) fed from answered requests.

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
import shutil
import tempfile
import threading
from pathlib import Path
from typing import Any

import numpy as np

import jobstore as J
from handpose.bundle import read_manifest, write_json_atomic
from handpose.clock import utc_now
from jobstore import Job, JobStore, validate_settings
from service.alarm import LayoutAlarm
from service.archives import ArchiveError
from service.config import AlarmConfig, JobSettings
from service.intake import NAME, IntakeError, count_pairs, take_pairs
from service.layout import parse_layout
from service.recent import RecentPairs
from service.runners import Runner, make_runner

log = logging.getLogger("service.jobs")


class Adaptations:
    """Jobs of one service: create (with intake), list, cancel, and the background work:
    recovery at start, handing queued jobs to the runner, activating done ones."""

    def __init__(self, data_dir: Path, registry, settings: JobSettings | None = None,
                 alarm: AlarmConfig | None = None):
        self.settings = settings or JobSettings()
        self.alarm_config = alarm or AlarmConfig()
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
        write_json_atomic(self.data_dir / "layout.json", layout)
        with self._lock:
            self._alarm_for = None  # the alarm starts over with the new figures
        return layout

    # ----- jobs --------------------------------------------------------------------------
    def create(self, layout: str | None, source: dict, settings: Any, archive: Path | None = None,
               activate: bool = True) -> Job:
        """A queued job (handed to the runner). source: {"kind": "upload"} with `archive`,
        {"kind": "recent"} or {"kind": "dataset", "name": NAME}. IntakeError, ArchiveError or a JobError
        (SettingsError, LayoutBusy) when refused; nothing is kept then."""
        cfg = self.settings
        layout = layout or self.layout().get("name")
        if not isinstance(layout, str) or not NAME.match(layout):
            raise IntakeError("invalid_layout", "layout: the new layout's name (letters, digits, '.', '_', '-')",
                              "layout")
        settings = validate_settings(settings)
        busy = [j for j in self.store.list(limit=1000, layout=layout) if j.live]
        if busy:  # checked again, atomically, by the store
            raise IntakeError("layout_busy", f"layout {layout!r} already has a live job {busy[0].id}", "layout")
        engine = getattr(self.registry, "engine", None)
        if engine is None:
            raise IntakeError("no_active_bundle", "no bundle is active to adapt from")
        job_id = os.urandom(6).hex()
        job_dir = self.data_dir / "jobs" / job_id
        try:
            job_dir.mkdir(parents=True)
            pairs = take_pairs(source, archive, job_dir, self.data_dir, self.recent, cfg.max_pairs_bytes,
                               cfg.max_pairs_members)
            count = count_pairs(pairs)
            if count.usable < cfg.min_pairs:
                raise IntakeError("too_few_pairs",
                                  f"{count.usable} usable pairs ({count.unpaired} unpaired and {count.undecodable} "
                                  f"undecodable files skipped), at least {cfg.min_pairs} needed", "pairs")
            # A job accepted is a job that can run: its own batch_size against the pairs it adapts on.
            refusal = J.batch_refusal(settings, J.adaptation_pairs(count.usable, settings), count.usable)
            if refusal:
                raise IntakeError("invalid_settings", refusal, "settings.batch_size")
            layout_info = self.layout()
            intr = layout_info.get("intrinsics") if layout_info.get("name") == layout else None
            spec = {"layout": layout, "source": {**source, "pairs": count.usable, "skipped_unpaired": count.unpaired,
                                                 "skipped_undecodable": count.undecodable},
                    "pairs_dir": str(pairs.resolve()), "work_dir": str((job_dir / "work").resolve()),
                    "bundles_dir": str((job_dir / "out").resolve()), "base_bundle_id": engine.bundle_id,
                    "base_bundle_dir": str(Path(engine.bundle_dir).resolve()), "settings": settings,
                    "intrinsics": intr, "min_pairs": cfg.min_pairs, "activate": bool(activate)}
            job = self.store.create(layout, spec, job_id=job_id)  # LayoutBusy when another process won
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
            self.store.set_result(job.id, activated=True, activated_at=utc_now())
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
                if self.alarm_config.readapt and self.recent is not None:
                    try:
                        self.create(None, {"kind": "recent", "reason": "alarm"}, {})
                    except (IntakeError, ArchiveError, J.JobError) as exc:
                        log.warning("alarm: no re-adaptation started (%s)", exc)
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
                self.alarm = LayoutAlarm(manifest.rotation, self.alarm_config, k)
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
