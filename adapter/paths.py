"""Where the repository keeps its files, and where the shared data lives."""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
MODELS_DIR = REPO_ROOT / "models"
DEFAULT_CHECKPOINT = MODELS_DIR / "pretrained" / "detnet_light.pt"


def shared_dir() -> Path:
    """The project's shared folder (holds data/, paper/): $S2DHAND_SHARED, else ../shared."""
    return Path(os.environ.get("S2DHAND_SHARED", REPO_ROOT.parent / "shared"))
