"""The settings of one S2DHand adaptation (`AdaptConfig`: the command line of `python -m adapter
adapt` is built from its fields, adapter.cli) and how a stored run's settings are compared with
a fresh one's before it is resumed."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

from adapter import s2dhand
from adapter.checkpoint import ADAPT_SETTINGS_ADDED, completed_record, settings_differ
from adapter.cli import setting
from adapter.data.pairs import MAX_SKIPPED
from adapter.errors import ConfigError, StaleStateError
from adapter.loss import WEIGHTS, LossWeights
from adapter.runtime import PRECISIONS
from adapter.teacher import WEIGHTS_3D, check_weight_3d
from handpose.crop import LABEL_FRAMES


@dataclass(frozen=True)
class AdaptConfig:
    """Every setting of one adaptation; the command line is built from these fields
    (adapter.cli), and the paper's defaults reproduce its runs."""

    checkpoint: str = setting("models/pretrained/detnet_light.pt", "the pre-trained DetNet to adapt")
    data: str = setting("data/h1", "a generated headset set, or a folder of pairs (view1/NAME.png beside "
                        "view2/NAME.png)")
    split: str = setting("adapt", "the headset set's split to adapt on")
    cams: tuple[str, str] = setting(("top_left", "top_right"), "the headset set's two cameras (view 1, view 2)")
    out: str = setting("runs/adapt", "folder for adapted.pt, the resumable last.pt and log.json")
    epochs: int = setting(3, "passes over the pairs")
    batch_size: int = setting(32, "pairs per step")
    lr: float = setting(5e-4, "the student's Adam learning rate")
    teacher_momentum: float = setting(0.99, "teacher EMA m: θ̄ <- m θ̄ + (1 - m) θ after every step")
    rotation_momentum: float = setting(0.999, "R update η: R <- mean_SO(3)(η R, (1 - η) batch R)")
    n_init: int = setting(1000, "pairs the initial R is averaged over")
    limit: int = setting(0, "adapt on the first N pairs only (0: all)")
    max_skipped: float = setting(MAX_SKIPPED, "share of a folder's pairs that may be unusable (no partner, "
                                 "unreadable: skipped and listed in the log) before the run is refused")
    alpha: float = setting(0.7, "pseudo-label blend: α ABM + (1 - α) RGR")
    beta: float = setting(math.inf, "ABM attention base: 1 (average), 2.718... (softmax) or inf (most confident)")
    use_abm: bool = setting(True, "attention-based merging", flag="abm")
    use_rgr: bool = setting(True, "rotation-guided refinement", flag="rgr")
    rgr_iters: int = setting(20, "L-BFGS iterations of RGR")
    scale: str = setting("rms", "how view 2 is brought to view 1's scale before merging (s2dhand.relative_scale)",
                         choices=s2dhand.SCALES)
    weight_3d: str = setting("teacher", "where the delta / location targets count (target_weights)",
                             choices=WEIGHTS_3D)
    loss_heatmap: float = setting(WEIGHTS.heatmap, "weight of the loss's heatmap term (0: left out)")
    loss_delta: float = setting(WEIGHTS.delta, "weight of the delta (bone direction) term")
    loss_location: float = setting(WEIGHTS.location, "weight of the location term")
    loss_readout: float = setting(WEIGHTS.readout, "weight of the read-out term (the joints as DetNet reads them "
                                  "against the pseudo-labels; adapter.loss; 0: the paper's loss)")
    bone_norm: bool = setting(True, "location targets divided by their own 0 -> 9 bone, as DetNet's are "
                              "(--no-bone-norm: the pseudo-labels as they are)")
    freeze_bn: bool = setting(False, "keep the student's BatchNorm statistics, the pre-trained ones, never updated")
    frame: str = setting("camera", "where the views' joints are related: camera (the paper's: as the network gives "
                         "them) or ray (taken as each crop's ray frame and rotated to its camera with the "
                         "crop's intrinsics and box before R, the merge and the refinement, the labels rotated "
                         "back; needs a generated set: docs/results/crop_ray.md)", choices=LABEL_FRAMES)
    precision: str = setting("auto", "fp32, bf16 autocast, or auto: fp32 where bf16 is not native, else "
                             "the faster of the two on the first batch whose loss matches (adapter.runtime)",
                             choices=PRECISIONS)
    device: str = setting("cpu", "where to adapt: cpu, cuda, cuda:N")
    compile: bool = setting(False, "torch.compile the student's forward and loss (about a minute to compile)")
    threads: int = setting(0, "torch intra-op threads (0: torch's default, one per core; on a shared, busy "
                           "machine 1 was faster: docs/results/train_speed.md)")
    seed: int = setting(0, "seed of the batch order and of everything random")
    stop_after: int = setting(0, "end this invocation after N steps with a resumable state (0: never)")
    save_every: int = setting(0, "also save the resumable state every N steps of an epoch (0: at epoch ends)")

    def __post_init__(self) -> None:  # refused when configured, before minutes of loading
        check_weight_3d(self.weight_3d)
        if self.scale not in s2dhand.SCALES:
            raise ConfigError(f"scale must be one of {s2dhand.SCALES}, got {self.scale!r}")
        for name in ("alpha", "teacher_momentum", "rotation_momentum", "max_skipped"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if not self.beta > 0:
            raise ConfigError(f"beta must be > 0 (1, 2.718... or inf), got {self.beta}")
        for name in ("epochs", "n_init", "limit", "rgr_iters", "stop_after", "save_every", "threads"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.batch_size < 1:
            raise ConfigError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.precision not in PRECISIONS:
            raise ConfigError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.frame not in LABEL_FRAMES:
            raise ConfigError(f"frame must be one of {LABEL_FRAMES}, got {self.frame!r}")

    @property
    def loss_weights(self) -> LossWeights:
        return LossWeights(self.loss_heatmap, self.loss_delta, self.loss_location, self.loss_readout)


def config_record(cfg: AdaptConfig) -> dict:
    """The config as stored in checkpoints, logs and experiment cells (JSON types: tuples
    become lists, inf stays a float), so stored and fresh configs compare equal."""
    return json.loads(json.dumps(asdict(cfg), default=str))


# Settings that change how long a run goes or how often it saves, not what it computes.
_RUN_LENGTH = ("epochs", "stop_after", "save_every")


def stored_config(record: dict) -> dict:
    """A stored config record, completed with the settings added since it was written (as
    those runs behaved; the old `bf16` bool as its `precision`: adapter.checkpoint), so it
    compares equal to the same run's fresh record."""
    return completed_record(record, config_record(AdaptConfig()), ADAPT_SETTINGS_ADDED)


def check_resumable(state: dict, cfg: AdaptConfig, source_sha256: str, path: Path) -> None:
    """Refuse to continue a state that is not this run: a different pre-trained file (same
    name, new bytes included) or different settings. Only the length (epochs, stop_after,
    save_every) may differ: a finished run can be extended."""
    diff = settings_differ(stored_config(state.get("adapt_config", {})), config_record(cfg), _RUN_LENGTH)
    if state.get("source_sha256") != source_sha256:
        raise StaleStateError(f"{path} was made from another pre-trained model than {cfg.checkpoint} "
                              f"(sha256 {str(state.get('source_sha256'))[:12]} vs {source_sha256[:12]}); "
                              "delete it or choose another --out")
    if diff:
        raise StaleStateError(f"{path} was made with other settings ({', '.join(diff)}); "
                              "delete it or choose another --out")
