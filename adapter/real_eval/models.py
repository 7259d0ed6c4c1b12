"""The models the real-image tables score: the shipped ones, the distillations and the
adaptation runs found under runs/real (git-ignored), and the names the tables give them."""

from __future__ import annotations

import json
from pathlib import Path

from adapter.paths import REPO_ROOT
from adapter.real_eval.capture import PAIRS

SHIPPED = {"real": "models/pretrained/detnet_light_real.pt", "cross": "models/pretrained/detnet_light.pt",
           "indomain": "models/pretrained/detnet_light_indomain.pt"}
RUNS_DIR = REPO_ROOT / "runs" / "real"  # adaptation runs and distillations (git-ignored)
PREDICTIONS_DIR = RUNS_DIR / "predictions"  # predict.model_predictions' cache


def run_dir(model: str, a: int, b: int, loss_readout: float = 0.0, runs: Path = RUNS_DIR) -> Path:
    """runs/real/MODEL_A_B; with a read-out loss weight W, MODEL_readoutW_A_B (not picked up by
    the tables, which show the adapt command's defaults)."""
    tag = f"_readout{loss_readout:g}" if loss_readout else ""
    return runs / f"{model}{tag}_{a}_{b}"


def distilled_models(runs: Path = RUNS_DIR) -> dict[str, Path]:
    """Finished distillations under runs/real: folder name (distill_*) -> its checkpoint."""
    return {d.name: d / "detnet_light.pt" for d in sorted(runs.glob("distill*"))
            if (d / "detnet_light.pt").is_file() and (d / "distill.json").is_file()}


def distill_records(runs: Path = RUNS_DIR) -> dict[str, dict]:
    """Each finished distillation's record (its distill.json): folder name -> record."""
    return {k: json.loads((p.parent / "distill.json").read_text()) for k, p in distilled_models(runs).items()}


def source_models(runs: Path = RUNS_DIR) -> dict[str, Path]:
    """Every model S2DHand may start from here: the shipped ones and the distilled ones."""
    return {**{k: REPO_ROOT / v for k, v in SHIPPED.items()}, **distilled_models(runs)}


def method_name(model: str) -> str:
    """The tables' name of a starting model: 'shipped cross', 'distilled fused', ..."""
    return f"shipped {model}" if model in SHIPPED else f"distilled {model.removeprefix('distill_')}"


def adapted_name(model: str) -> str:
    """The tables' name of a model after S2DHand on a pair: 'adapted cross', 'distilled fused + adapted'."""
    return f"adapted {model}" if model in SHIPPED else f"{method_name(model)} + adapted"


def adapted_runs(runs: Path = RUNS_DIR) -> dict[tuple[str, int, int], Path]:
    """Finished adaptation runs under runs/real: (source model, a, b) -> adapted.pt."""
    found = {}
    for model in source_models(runs):
        for a, b in PAIRS:
            path = run_dir(model, a, b, runs=runs) / "adapted.pt"
            if path.is_file():
                found[(model, a, b)] = path
    return found
