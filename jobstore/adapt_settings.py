"""A job's adapt settings: the `adapt` command's options a job may set, each with its check
(the service validates a request with these before anything is stored; the worker passes
them to AdaptConfig), and how many of a job's pairs it adapts on."""

from __future__ import annotations

from typing import Any

from jobstore.errors import SettingsError


def _int(lo: int):
    # JSON Schema's "integer" (the schema's JOB_SETTINGS) takes 32.0 as well as 32, so the
    # intake does too; validate_settings stores it as the int.
    def check(v: Any) -> bool:
        return (isinstance(v, int) or (isinstance(v, float) and v.is_integer())) and not isinstance(v, bool) and v >= lo

    check.integer = True  # type: ignore[attr-defined]
    return check


def _num(lo: float, hi: float = float("inf"), open_lo: bool = False):
    return lambda v: (isinstance(v, (int, float)) and not isinstance(v, bool)
                      and (v > lo if open_lo else v >= lo) and v <= hi)


SETTINGS = {
    "epochs": _int(1), "limit": _int(0), "batch_size": _int(1), "n_init": _int(1), "lr": _num(0.0, 1.0, True),
    "alpha": _num(0.0, 1.0), "beta": _num(0.0, float("inf"), True), "use_abm": lambda v: isinstance(v, bool),
    "use_rgr": lambda v: isinstance(v, bool), "rgr_iters": _int(1), "scale": lambda v: v in ("rms", "lsq", "bone"),
    "weight_3d": lambda v: v in ("teacher", "peak", "label"), "precision": lambda v: v in ("fp32", "bf16", "auto"),
    "bf16": lambda v: isinstance(v, bool),  # the old form of precision (true: bf16, false: fp32)
    "seed": _int(0), "save_every": _int(0), "teacher_momentum": _num(0.0, 1.0), "rotation_momentum": _num(0.0, 1.0),
    # 0 by default, the paper's loss: 30 (the shipped model's distillation weight) adapted
    # worse on 5 of 6 real pairs (bench/results/real_adapt.json, docs/jobs.md)
    "loss_readout": _num(0.0, 1000.0),
}
HOLDOUT_EVERY = 5  # the worker holds out every 5th pair for the check (adapter.check.split_holdout)


def adaptation_pairs(usable: int, settings: dict[str, Any], holdout_every: int = HOLDOUT_EVERY) -> int:
    """How many of a job's `usable` pairs the worker adapts on: all but every
    `holdout_every`-th (held out for the check; adapter.check.split_holdout's rule), then at
    most settings["limit"] when set."""
    n = usable - usable // holdout_every if holdout_every > 1 else usable
    limit = settings.get("limit") or 0
    return min(n, limit) if limit else n


def batch_refusal(settings: dict[str, Any], adapting: int, usable: int,
                  holdout_every: int = HOLDOUT_EVERY) -> str | None:
    """Why a job's own `batch_size` cannot run on the pairs it adapts on (more than one batch
    is needed for a step), naming the settings key; None when it can or the job sets none (the
    worker then fits the batch to the pairs)."""
    batch = settings.get("batch_size")
    if batch is None or batch <= adapting:
        return None
    limit = f", then settings.limit {settings['limit']}" if settings.get("limit") else ""
    return (f"settings.batch_size {batch} is more than the {adapting} pairs this job adapts on ({usable} usable, "
            f"every {holdout_every}th held out for the check{limit}): send a batch_size of {adapting} or less, "
            "leave it out (the batch is then fitted to the pairs), or send more pairs")


def validate_settings(settings: Any) -> dict[str, Any]:
    """A job's adaptation settings (a JSON object of `adapt` options by name) checked;
    SettingsError names the first bad key."""
    if settings is None:
        return {}
    if not isinstance(settings, dict):
        raise SettingsError("settings must be a JSON object of adapt options by name", "settings")
    for key, value in settings.items():
        if key not in SETTINGS:
            raise SettingsError(f"unknown setting {key!r}; known: {', '.join(sorted(SETTINGS))}", "settings")
        if key == "beta" and value == "inf":
            continue
        if not SETTINGS[key](value):
            raise SettingsError(f"setting {key!r} has a bad value {value!r}", "settings")
    return {k: int(v) if getattr(SETTINGS[k], "integer", False) else v for k, v in settings.items()}
