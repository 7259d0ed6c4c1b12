"""Every method on one real set, by the project's metric (handpose.metrics: mm, wrist-aligned,
scaled to the reference's 0 -> 9 bone): per view Mono-M (the mean joint error of the view's
own prediction: Mono-M of a single view) and the median 2D error of the served 2D (the
method's uv in full-image px) against the set's 2D labels where it has 2D; per pair Mono-M and
Dual-M (rows.pair_row: the calibrated R, the estimator's, the paper's initial R). A method that
found no hand on some crops (MediaPipe: `found`) is scored on the crops it found, and says how
many; the networks answer on every crop. Frames that trained a model (a set's train_frames)
are scored apart from the held-out ones. A set labelled in 2D only (RealSet.has_3d False) gets
its 2D error only: no Mono-M (None), no pairs."""

from __future__ import annotations

import numpy as np

from adapter.real_eval.predict import select
from adapter.real_eval.rows import pair_frames_row
from adapter.real_eval.sets import RealSet, frames_subsets
from handpose.metrics import joint_errors

PAIR_KEYS = ("mono_m", "dual_m_calibrated_r", "dual_m_estimated_r", "dual_m_paper_r")


def found_frames(pred_view: dict) -> np.ndarray:
    """The frames (N,) of a view's prediction the method answered on (all without `found`)."""
    found = pred_view.get("found")
    return pred_view["frames"] if found is None else pred_view["frames"][np.asarray(found, dtype=bool)]


def view_row(s: RealSet, c: int, pred_view: dict, frames: np.ndarray) -> dict:
    """One method on view c at some of its frames (N,): frames asked, frames scored (those
    it answered on), mono_m (mm; NaN when none, None for a set without 3D), px_2d_median /
    px_2d_mean (px, the served 2D against s.uv_at: the set's 2D labels, else its 3D reference
    projected; joints without a label left out; None where it has neither)."""
    scored = np.intersect1d(frames, found_frames(pred_view))
    row: dict = {"frames": int(len(frames)), "scored": int(len(scored)),
                 "mono_m": float("nan") if s.has_3d else None, "px_2d_median": None, "px_2d_mean": None}
    if not len(scored):
        return row
    p = select(pred_view, scored)
    if s.has_3d:
        row["mono_m"] = float(joint_errors(p["joints"], s.reference_at(c, scored)).mean())
    if s.uv is not None or np.isfinite(s.K[c]).all():
        err = np.linalg.norm(np.asarray(p["uv"], dtype=np.float64) - s.uv_at(c, scored), axis=-1)
        err = err[np.isfinite(err)]
        if len(err):
            row["px_2d_median"], row["px_2d_mean"] = float(np.median(err)), float(err.mean())
    return row


def pair_score(s: RealSet, a: int, b: int, pred: dict, frames: np.ndarray) -> dict:
    """One method on the pair (a, b) at common frames (N,): frames asked, scored (answered in
    both views) and rows.pair_row's figures there (PAIR_KEYS and the rest), NaN when none."""
    scored = np.intersect1d(np.intersect1d(frames, found_frames(pred["cams"][a])), found_frames(pred["cams"][b]))
    row: dict = {"frames": int(len(frames)), "scored": int(len(scored))}
    if not len(scored):
        return row | {k: float("nan") for k in PAIR_KEYS}
    return row | pair_frames_row(s, a, b, pred, scored) | {"frames": int(len(frames)), "scored": int(len(scored))}


def _subsets(frames: np.ndarray, train_frames: tuple[int, int] | None,
             answered: np.ndarray | None) -> dict[str, np.ndarray]:
    """all[, held_out, trained (train_frames given)][, answered: those every method answered on,
    given where some method missed some crops of the set]."""
    parts = {"all": frames} if train_frames is None else frames_subsets(train_frames, frames)
    if answered is not None:
        parts["answered"] = np.intersect1d(frames, answered)
    return {k: v for k, v in parts.items() if len(v)}


def answered_by_all(s: RealSet, methods: dict[str, dict], c: int) -> np.ndarray:
    """View c's frames (N,) every method answered on (found_frames of each)."""
    out = s.frames[c]
    for p in methods.values():
        out = np.intersect1d(out, found_frames(p["cams"][c]))
    return out


def mean_of(rows: list[dict], key: str) -> float:
    """The mean of `key` over rows that have a finite one (NaN when none)."""
    vals = [r[key] for r in rows if r.get(key) is not None and np.isfinite(r[key])]
    return float(np.mean(vals)) if vals else float("nan")


def score_set(s: RealSet, methods: dict[str, dict], train_frames: tuple[int, int] | None = None) -> dict:
    """Every method on every view and pair of a set. methods {name: predictions in
    predict.model_predictions' form (optionally `found` per view)}. Returns {"views": {view:
    {subset: {method: view_row}}}, "pairs": {"a-b": {subset: {method: pair row}}}, "mean":
    {subset: {method: {mono_m (mean over views), px_2d_median (mean of the views' medians),
    dual_m_calibrated_r, mono_m_pairs (means over pairs)}}}}; subsets: all[, held_out,
    trained] (train_frames [first, end) given)[, answered: the frames every method answered
    on, where one missed some: all methods on the same frames]."""
    answered: dict = {c: answered_by_all(s, methods, c) for c in s.frames}
    if all(len(answered[c]) == len(s.frames[c]) for c in s.frames):
        answered = dict.fromkeys(s.frames)  # every method answered everywhere: no such subset
    pairs_scored = s.pairs if s.has_3d else ()  # a 2D-only set has no Mono-M / Dual-M
    views = {s.views[c]: {sub: {m: view_row(s, c, p["cams"][c], fr) for m, p in methods.items()}
                          for sub, fr in _subsets(s.frames[c], train_frames, answered[c]).items()}
             for c in sorted(s.frames)}
    pairs = {f"{a}-{b}": {sub: {m: pair_score(s, a, b, p, fr) for m, p in methods.items()}
                          for sub, fr in _subsets(s.common_frames(a, b), train_frames, None if answered[a] is None
                                                  else np.intersect1d(answered[a], answered[b])).items()}
             for a, b in pairs_scored}
    mean: dict[str, dict] = {}
    for sub in dict.fromkeys(k for v in views.values() for k in v):
        mean[sub] = {}
        for m in methods:
            vr = [v[sub][m] for v in views.values() if sub in v]
            pr = [p[sub][m] for p in pairs.values() if sub in p]
            mean[sub][m] = {"mono_m": mean_of(vr, "mono_m") if s.has_3d else None,
                            "px_2d_median": mean_of(vr, "px_2d_median"),
                            "scored": int(sum(r["scored"] for r in vr)), "frames": int(sum(r["frames"] for r in vr)),
                            "pairs": len(pr), "mono_m_pairs": mean_of(pr, "mono_m"),
                            "dual_m_calibrated_r": mean_of(pr, "dual_m_calibrated_r"),
                            "dual_m_estimated_r": mean_of(pr, "dual_m_estimated_r")}
    return {"views": views, "pairs": pairs, "mean": mean}
