"""The re-adaptation worker: claim a job from the SQLite store, run it, record every step.

    python -m adapter worker --db DATA/jobs.sqlite --job ID     # one job (local and Ray runners)
    python -m adapter worker --db DATA/jobs.sqlite              # claim jobs until stopped (queue mode)

A job (jobstore/) names a folder of unlabeled pairs of the new layout, the active
bundle to start from, the folder new bundles go into, and adapt settings. The worker:

1. running: holds out every 5th pair for the check, adapts the active bundle's checkpoint on
   the rest (adapter.adapt, resumable: a re-claimed interrupted job continues from
   <work>/adapt/last.pt), recording each step's losses in the store; a batch_size the job
   does not set is adapt's 32 fitted to its pairs;
2. exporting: writes the adapted network and its learned R as a bundle (adapter.export,
   parity-checked on the job's own pairs);
3. checking: the label-free check (adapter.check) against the active network with R
   re-initialised on the new pairs; figures to the bundle's check.json and the job record;
   the job ends ``done`` (the service then activates the bundle) or ``rejected``.

SIGTERM stops adaptation after the current step with its state saved; the job then ends
``cancelled`` if a cancel was asked for, else ``interrupted`` (resumable). Any error ends it
``failed`` with a one-line reason. Exit codes: 0 the job ended (any state), 1 a failure,
130 stopped by a signal, 3 nothing to claim with --job.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
import traceback
from pathlib import Path

import numpy as np
import torch

import jobstore as J
from adapter.checkpoint import legacy_precision
from adapter.errors import JobFailed
from handpose.bundle import verify_bundle, write_check
from jobstore import Job, JobStore

MIN_PAIRS = 16  # below this the held-out fifth says nothing


def _adapt_default(name: str):
    from dataclasses import fields

    from adapter.adapt import AdaptConfig

    return next(f.default for f in fields(AdaptConfig) if f.name == name)


_ADAPT_BATCH_SIZE: int = _adapt_default("batch_size")


def _cancel_watch(store: JobStore, job_id: str, stop: threading.Event, poll_s: float = 0.5) -> None:
    """A cancel asked for in the store (queue mode: nobody may signal this process) turns into
    SIGTERM to ourselves, which adapt handles between steps."""
    while not stop.wait(poll_s):
        try:
            if store.get(job_id).cancel_requested:
                os.kill(os.getpid(), signal.SIGTERM)
                return
        except Exception:  # a locked or briefly missing store: ask again next time
            continue


def run_job(store: JobStore, job: Job) -> str:
    """Run a claimed (``running``) job to its end; returns the final state."""
    spec = job.spec
    try:
        return _run(store, job, spec)
    except Cancelled:
        store.transition(job.id, J.CANCELLED, error="cancelled")
        return J.CANCELLED
    except JobFailed as exc:
        store.transition(job.id, J.FAILED, error=f"{exc.code}: {exc}")
    except Exception as exc:  # any other error: the job fails with one line, the log keeps the trace
        store.log(job.id, "error", trace=traceback.format_exc(limit=8))
        store.transition(job.id, J.FAILED,
                         error=f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
    return J.FAILED


class Cancelled(Exception):
    """A cancel was asked for between two phases."""


def _go_on(store: JobStore, job_id: str) -> None:
    """Between phases: a cancel asked for in the meantime ends the job here."""
    if store.get(job_id).cancel_requested:
        raise Cancelled


def _stopped(store: JobStore, job_id: str) -> str:
    job = store.get(job_id)
    if job.cancel_requested:
        store.transition(job_id, J.CANCELLED, error="cancelled")
        return J.CANCELLED
    store.transition(job_id, J.INTERRUPTED, error="stopped by a signal; resumable")
    return J.INTERRUPTED


def _run(store: JobStore, job: Job, spec: dict) -> str:
    from adapter.adapt import AdaptConfig, PairSet, adapt, load_pairs
    from adapter.check import parse_intrinsics, read_crop_affines, run_check, split_holdout
    from adapter.data.datasets import FolderPairDataset
    from adapter.export.crops import data_parity_crops
    from adapter.export.sources import project_source
    from adapter.export.write import make_bundle_id, write_bundle

    pairs_dir, work = Path(spec["pairs_dir"]), Path(spec["work_dir"])
    base_dir = Path(spec["base_bundle_dir"])
    base = verify_bundle(base_dir)
    if not base.checkpoint or not (base_dir / base.checkpoint).is_file():
        raise JobFailed("no_checkpoint", f"bundle {base.bundle_id} carries no source checkpoint to adapt from")
    base_ckpt = base_dir / base.checkpoint
    store.log(job.id, f"loading pairs from {pairs_dir}")
    # The service counted the usable pairs already (min_pairs); skipped files are not a reason to stop.
    pairs = load_pairs(str(pairs_dir), "adapt", ("view1", "view2"), max_skipped=1.0)
    names = FolderPairDataset(pairs_dir, max_skipped=1.0).names
    if pairs.skipped:
        store.log(job.id, f"{len(pairs.skipped)} unusable pair(s) skipped", first=pairs.skipped[0])
    min_pairs = int(spec.get("min_pairs", MIN_PAIRS))
    if len(pairs) < min_pairs:
        raise JobFailed("too_few_pairs", f"{len(pairs)} usable pairs in {pairs_dir}, at least {min_pairs} needed")
    holdout_every = int(spec.get("holdout_every", J.HOLDOUT_EVERY))
    train_idx, held_idx = split_holdout(len(pairs), holdout_every)
    settings = dict(spec.get("settings", {}))
    if settings.get("limit"):  # adapt's --limit: the first N pairs of the adaptation part
        train_idx = train_idx[:settings["limit"]]
    # The intake checked the job's batch_size on its count of pairs; the pairs loaded here
    # (decoded once more) could be fewer: refused naming the settings key, not adapt's flag.
    refusal = J.batch_refusal(settings, len(train_idx), len(pairs), holdout_every)
    if refusal:
        raise JobFailed("invalid_settings", refusal)
    # No batch_size of its own: adapt's default (the paper's 32) fitted to the pairs, so a job
    # the intake accepted (S2DHAND_MIN_PAIRS, 16 by default) runs rather than failing on one batch.
    settings.setdefault("batch_size", min(_ADAPT_BATCH_SIZE, len(train_idx)))
    ti = torch.from_numpy(train_idx)
    train = PairSet(pairs.images1[ti], pairs.images2[ti], pairs.frames[train_idx])
    if settings.get("beta") == "inf":
        settings["beta"] = float("inf")
    # precision: AdaptConfig's "auto" (fp32 where bf16 is not native: emulated there, 130-160 s
    # a step at the paper's batch); a job that still sends the old `bf16` bool gets that
    settings = legacy_precision(settings)
    settings.setdefault("n_init", len(train))
    from dataclasses import fields

    if "save_every" in {f.name for f in fields(AdaptConfig)}:  # mid-epoch checkpoints, where adapt has them
        settings.setdefault("save_every", 1)  # a kill -9 then loses at most one step
    cfg = AdaptConfig(checkpoint=str(base_ckpt), data=str(pairs_dir), split="adapt", cams=("view1", "view2"),
                      out=str(work / "adapt"), **settings)
    adapted = work / "adapt" / "adapted.pt"
    if not adapted.exists():
        def on_step(entry: dict) -> None:
            done = entry["epoch"] * entry["steps_per_epoch"] + entry["step"] + 1
            store.record_step(job.id, done, entry["epochs"] * entry["steps_per_epoch"],
                              {k: entry.get(k) for k in ("loss", "heatmap", "location", "pseudo_shift_mm",
                                                         "r_drift_deg", "skipped")})

        store.log(job.id, f"adapting {base.bundle_id} on {len(train)} pairs ({len(held_idx)} held out)",
                  config={k: (str(v) if isinstance(v, float) and not np.isfinite(v) else v)
                          for k, v in vars(cfg).items()})
        summary = adapt(cfg, resume=True, pairs=train, on_step=on_step)
        if not summary["finished"]:
            return _stopped(store, job.id)
    _go_on(store, job.id)
    store.transition(job.id, J.EXPORTING)
    src = project_source(adapted, spec["layout"], None)
    parity = data_parity_crops(str(pairs_dir), "adapt", ("view1", "view2"), limit=8)
    bundles_dir = Path(spec["bundles_dir"])

    bundle_id = make_bundle_id(src.layout, src.model.cfg.trunk, "fp32", src.provenance["source_sha256"], src.rotation)
    bundle_dir = bundles_dir / bundle_id
    try:  # a job interrupted after exporting finds its bundle whole (the folder is renamed in at the end)
        verify_bundle(bundle_dir)
    except Exception:
        src.provenance.update({"job": job.id, "base_bundle": base.bundle_id})
        bundle_dir = write_bundle(src, bundles_dir, "fp32", parity, bundle_id=bundle_id, force=bundle_dir.exists(),
                                  intrinsics=spec.get("intrinsics"))
    store.set_result(job.id, bundle_id=bundle_id, bundle_dir=str(bundle_dir))
    _go_on(store, job.id)
    store.transition(job.id, J.CHECKING)
    hi = torch.from_numpy(held_idx)
    affines = read_crop_affines(pairs_dir, [names[int(pairs.frames[i])] for i in held_idx])
    intr = parse_intrinsics(spec.get("intrinsics"))
    figures = run_check(adapted, base_ckpt, pairs.images1[hi], pairs.images2[hi],
                        affines if intr is not None else None, intr, active_rotation=base.rotation)
    figures.update({"job": job.id, "layout": spec["layout"], "base_bundle": base.bundle_id, "bundle": bundle_id})
    write_check(bundle_dir, figures)
    store.set_result(job.id, check=figures)
    _go_on(store, job.id)
    if figures["accepted"]:
        store.transition(job.id, J.DONE)
        return J.DONE
    store.transition(job.id, J.REJECTED, error="check: " + "; ".join(figures["reasons"]))
    return J.REJECTED


def work_on(store: JobStore, job: Job) -> str:
    """Run a claimed job with the cancel watch; returns its final state."""
    stop = threading.Event()
    watch = threading.Thread(target=_cancel_watch, args=(store, job.id, stop), daemon=True)
    watch.start()
    try:
        return run_job(store, job)
    finally:
        stop.set()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m adapter worker", description=__doc__.splitlines()[0])
    p.add_argument("--db", required=True, help="the job store (the service's DATA_DIR/jobs.sqlite)")
    p.add_argument("--job", help="run this job only (it must be queued)")
    p.add_argument("--poll", type=float, default=2.0, help="queue mode: seconds between looks for work")
    p.add_argument("--once", action="store_true", help="queue mode: run at most one job, then exit")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    store = JobStore(a.db)
    if a.job:
        job = store.claim(job_id=a.job)
        if job is None:
            print(f"job {a.job} is not queued (state {store.get(a.job).state}); nothing to do", file=sys.stderr)
            return 3
        state = work_on(store, job)
        print(f"job {job.id}: {state}")
        return {J.FAILED: 1, J.INTERRUPTED: 130}.get(state, 0)
    # Queue mode: a SIGTERM between jobs ends the loop; during one, adapt saves and stops.
    stopping = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stopping.__setitem__("now", True))
    while not stopping["now"]:
        job = store.claim()
        if job is None:
            if a.once:
                return 0
            time.sleep(a.poll)
            continue
        state = work_on(store, job)
        print(f"job {job.id}: {state}", flush=True)
        if state == J.INTERRUPTED or a.once:
            break
    return 0


if __name__ == "__main__":
    sys.exit(main())
