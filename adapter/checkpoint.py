"""This project's own DetNet checkpoints: one file holding the weights and everything needed
to rebuild and trust them (trunk configuration, reference bone length, training config and
state for resuming). Files are written atomically (temporary file, then rename), so an
interrupted save never leaves a half-written checkpoint behind. The config records that older
runs stored are read here too: completed with the settings added since, so that a resumed or
repeated run compares equal to its fresh record."""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from adapter.detnet import READOUTS, DetNet, DetNetConfig, check_state_dict
from adapter.errors import CheckpointError
from handpose.bundle import file_sha256  # one hash for bundles and checkpoints (re-exported)

__all__ = ["FORMAT", "CheckpointError", "file_sha256", "save_checkpoint", "read_checkpoint", "load_checkpoint",
           "set_readout", "trained_frame", "legacy_precision", "completed_record", "settings_differ",
           "ADAPT_SETTINGS_ADDED", "HOW_RUN"]

FORMAT = "s2dhand-detnet/1"


def save_checkpoint(path: str | Path, model: DetNet, **extra: Any) -> Path:
    """Write `model` (weights + config) and `extra` (JSON-like values, optimizer states...)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "config": model.cfg.to_dict(),
               "state_dict": model.state_dict(), **extra}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The raw payload of a checkpoint, checked for format; raises CheckpointError."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        # torch's own message runs to several lines of advice about weights_only: not this case
        raise CheckpointError(f"checkpoint {path} is corrupt or not a torch file ({type(exc).__name__}); "
                              "point --checkpoint at a file written by this project") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a {FORMAT} checkpoint "
                              "(a published S2DHand state dict imports with adapter.detnet.load_reference_checkpoint)")
    return payload


def load_checkpoint(path: str | Path, trunk: str | None = None) -> tuple[DetNet, dict[str, Any]]:
    """Rebuild the DetNet of a checkpoint. `trunk`: refuse a checkpoint of another size.

    Returns (model in eval mode, the full payload)."""
    payload = read_checkpoint(path)
    cfg = DetNetConfig.from_dict(payload["config"])
    if trunk is not None and cfg.trunk != trunk:
        raise CheckpointError(f"checkpoint {path} holds a {cfg.trunk!r} trunk, expected {trunk!r}")
    model = DetNet(cfg)
    try:
        check_state_dict(model, payload["state_dict"])
    except ValueError as exc:
        raise CheckpointError(f"checkpoint {path}: {exc}") from exc
    model.load_state_dict(payload["state_dict"])
    return model.eval(), payload


def trained_frame(payload: dict) -> str:
    """The frame a checkpoint's joints are in: its adaptation's --frame, else its
    pre-training's --label-frame; camera for checkpoints that say neither (all of them were
    trained on camera-frame labels)."""
    adapted = (payload.get("adapt_config") or {}).get("frame")
    return adapted or (payload.get("pretrain_config") or {}).get("label_frame", "camera")


# --------------------------------------------------------------------------- older records

# adapter.adapt_config.AdaptConfig's settings added after runs were first recorded: a config record
# without one ran as its default (completed_record).
ADAPT_SETTINGS_ADDED = ("weight_3d", "loss_heatmap", "loss_delta", "loss_location", "bone_norm", "freeze_bn",
                        "save_every", "max_skipped", "device", "compile", "threads", "frame", "loss_readout")
# Settings that change where and how fast a run computes, not what: a run may resume elsewhere.
HOW_RUN = ("device", "compile", "threads")


def legacy_precision(record: dict) -> dict:
    """A stored config record with the old `bf16` bool (true: bf16 autocast, false: fp32)
    as the `precision` setting that replaced it; other records come back unchanged."""
    if "bf16" not in record:
        return dict(record)
    record = dict(record)
    bf16 = record.pop("bf16")
    record.setdefault("precision", "bf16" if bf16 else "fp32")
    return record


def completed_record(record: dict, defaults: dict, added: Iterable[str]) -> dict:
    """A config record an older run stored (in its checkpoints, logs, experiment cells),
    completed so that it compares equal to the same run's fresh record: each setting of
    `added` it lacks takes its value in `defaults` (a fresh record of the default config: how
    every run behaved before the setting existed), and the old `bf16` bool becomes its
    `precision` (legacy_precision)."""
    added = set(added)
    return {**{k: v for k, v in defaults.items() if k in added}, **legacy_precision(record)}


def settings_differ(stored: dict, wanted: dict, ignore: tuple[str, ...] = ()) -> list[str]:
    """The settings in which a stored config record (completed: adapter.adapt_config.stored_config)
    and a wanted one differ, less `ignore` and where the run is computed (HOW_RUN). A wanted
    precision "auto" matches any stored one: the stored run's choice is what auto resumes with."""
    skip = set(ignore) | set(HOW_RUN)
    stored = {k: v for k, v in stored.items() if k not in skip}
    wanted = {k: v for k, v in wanted.items() if k not in skip}
    if wanted.get("precision") == "auto" and "precision" in stored:
        wanted["precision"] = stored["precision"]
    return sorted(k for k in set(stored) | set(wanted) if stored.get(k) != wanted.get(k))


def set_readout(path: str | Path, readout: str, out: str | Path | None = None) -> Path:
    """Rewrite a checkpoint with another read-out (adapter.detnet `readout`): the same weights,
    history and every other entry; only how joints are read from the maps changes. Written
    atomically to `out` (default: in place). Returns the path written."""
    if readout not in READOUTS:
        raise CheckpointError(f"unknown read-out {readout!r}; expected one of {READOUTS}")
    model, payload = load_checkpoint(path)  # checks the weights before anything is written
    model.cfg = replace(model.cfg, readout=readout)
    extra = {k: v for k, v in payload.items() if k not in ("format", "config", "state_dict")}
    return save_checkpoint(Path(out or path), model, **extra)


def main(argv: list[str] | None = None) -> int:
    """`python -m adapter readout CHECKPOINT {weighted,argmax} [--out PATH]`."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m adapter readout",
                                description="set how a checkpoint's DetNet reads joints from its maps")
    p.add_argument("checkpoint", type=Path)
    p.add_argument("readout", choices=READOUTS)
    p.add_argument("--out", type=Path, default=None, help="write here instead of in place")
    args = p.parse_args(argv)
    before = DetNetConfig.from_dict(read_checkpoint(args.checkpoint)["config"]).readout
    written = set_readout(args.checkpoint, args.readout, args.out)
    print(f"{written}: read-out {before} -> {args.readout}")
    return 0
