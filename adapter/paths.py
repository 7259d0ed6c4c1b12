"""Where the repository keeps its files, and where the shared data lives."""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
MODELS_DIR = REPO_ROOT / "models"
# The shipped default: the synthetic-source model distilled on real colour crops (models/README.md).
DEFAULT_CHECKPOINT = MODELS_DIR / "pretrained" / "detnet_light_real.pt"
BUNDLES_DIR = MODELS_DIR / "bundles"  # model bundles (handpose/bundle.py), the shipped one among them
# Real data the repository carries (a clone has no ../shared): the STB pair and articulations.
ASSETS_DIR = REPO_ROOT / "assets"
STB_DIR = ASSETS_DIR / "stb"
SHARED_ENV = "S2DHAND_SHARED"


def shared_dir() -> Path:
    """The project's shared development folder (data/, paper/): $S2DHAND_SHARED, else ../shared.

    A development aid only: nothing the main job or the generator needs is read from it."""
    env = os.environ.get(SHARED_ENV)
    return Path(env) if env else REPO_ROOT.parent / "shared"
