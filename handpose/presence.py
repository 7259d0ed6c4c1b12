"""Is there a hand in a crop? The per-view `hand_found` / `quality` of every pose answer.

DetNet always answers 21 joints, whatever it is shown; a crop of a table, or a blank
image, still gets a pose. What separates a hand from background is read from the network's
own outputs (no second model), one number per view:

    quality = w . (log mean_j c_j,  log mean_b |J_b - J_parent(b)|) + bias      hand_found = quality >= threshold

with c (21,) the heatmap maxima (the answer's `confidence`) and J (21, 3) the joints in bone
units (the graph's output, before any hand scale): on background the heatmaps are flat and
the location maps collapse towards a small average hand, so both numbers drop. Either alone
separates hand from background crops less well than the two together (measured on the shipped
model by bench/bench_presence.py; the figures are in docs/bundles.md).
`w`, `bias` (a class-balanced logistic fit, so `quality` is the log-odds of "hand") and the
threshold are measured at export on hand and background crops (adapter/presence.py) and
stored in the bundle's manifest (`hand_presence`, handpose/bundle.py), so each model brings
its own. A bundle written before that field existed (schema version 1) uses `FALLBACK`, the
shipped light model's own fit.

numpy only: the engine (ONNX Runtime) and the export (torch) compute it with the same code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from handpose.skeleton import PARENTS

FEATURES = ("log_mean_confidence", "log_mean_bone")
STATISTIC = ("w . (log mean heatmap maximum over the 21 joints, log mean length of the 20 bones in "
             "reference-bone units) + bias; the log-odds of a hand from a class-balanced logistic fit")
_FLOOR = 1e-6  # log guard: a confidence or bone length of exactly 0


def presence_features(confidence: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """The statistic's inputs. confidence (..., 21) heatmap maxima in [0, 1]; joints
    (..., 21, 3) in bone units (any root, mirrored or not: lengths only) -> (..., 2)
    (log mean confidence, log mean bone length)."""
    c = np.asarray(confidence, dtype=np.float64)
    j = np.asarray(joints, dtype=np.float64)
    child = np.arange(1, j.shape[-2])
    bones = np.linalg.norm(j[..., child, :] - j[..., np.asarray(PARENTS)[child], :], axis=-1)
    return np.stack([np.log(np.maximum(c.mean(-1), _FLOOR)), np.log(np.maximum(bones.mean(-1), _FLOOR))], -1)


@dataclass(frozen=True)
class HandPresence:
    """The rule of one model: quality = features @ weights + bias; hand_found = quality >=
    threshold. source: 'manifest' (the bundle's own) or 'fallback' (a bundle without one)."""

    weights: tuple[float, float]
    bias: float
    threshold: float
    source: str = "manifest"
    figures: dict = field(default_factory=dict)  # what export measured (manifest `hand_presence`)

    def quality(self, confidence: np.ndarray, joints: np.ndarray) -> np.ndarray:
        """(...,) float64 log-odds of a hand, from confidence (..., 21) and joints (..., 21, 3) bone units."""
        return presence_features(confidence, joints) @ np.asarray(self.weights, dtype=np.float64) + float(self.bias)

    def found(self, quality: np.ndarray) -> np.ndarray:
        """(...,) bool: quality at or above the threshold."""
        return np.asarray(quality) >= self.threshold

    def to_manifest(self) -> dict[str, Any]:
        """The manifest's `hand_presence` object (figures included)."""
        return {"statistic": STATISTIC, "features": list(FEATURES), "weights": [float(w) for w in self.weights],
                "bias": float(self.bias), "threshold": float(self.threshold), **self.figures}

    @classmethod
    def from_manifest(cls, d: dict[str, Any]) -> HandPresence:
        """Parse a manifest's `hand_presence`; ValueError naming the key when malformed."""
        if not isinstance(d, dict):
            raise ValueError("hand_presence must be an object")
        if d.get("features") != list(FEATURES):
            raise ValueError(f"hand_presence.features must be {list(FEATURES)} (this reader's statistic), "
                             f"got {d.get('features')!r}")
        w = d.get("weights")
        if not (isinstance(w, list) and len(w) == len(FEATURES) and all(_finite(v) for v in w)):
            raise ValueError(f"hand_presence.weights must be {len(FEATURES)} finite numbers, got {w!r}")
        for key in ("bias", "threshold"):
            if not _finite(d.get(key)):
                raise ValueError(f"hand_presence.{key} must be a finite number, got {d.get(key)!r}")
        known = {"statistic", "features", "weights", "bias", "threshold"}
        return cls((float(w[0]), float(w[1])), float(d["bias"]), float(d["threshold"]), "manifest",
                   {k: v for k, v in d.items() if k not in known})


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


# The shipped light model's own fit (models/bundles/DEFAULT, `make bundle`), used for a bundle
# whose manifest has no `hand_presence` (schema version 1, written before it existed): those
# bundles are this project's light models, and a fit of the same statistic on one of them beats
# no rule. A bundle that brings its own never uses it.
FALLBACK = HandPresence(weights=(2.5044212710188614, 9.096324818929888), bias=18.096512982714614,
                        threshold=0.063647914826781, source="fallback")  # stb-light-fp32-c904039a67's


# --------------------------------------------------------------------------- measuring (export)

def fit_presence(hand: np.ndarray, background: np.ndarray, l2: float = 1e-2, steps: int = 2000,
                 lr: float = 0.5) -> tuple[tuple[float, ...], float]:
    """Weights and bias of the statistic: a logistic regression of hand (1) against
    background (0), classes weighted equally, L2 `l2` on standardised features (the classes
    are often separable: unregularised, the weights would grow without bound), plain
    gradient descent for `steps` (deterministic). hand (Nh, F), background (Nb, F) features
    (presence_features: F = 2) -> ((w1, ..., wF), bias) on the raw features."""
    hand, background = np.asarray(hand, np.float64), np.asarray(background, np.float64)
    if len(hand) == 0 or len(background) == 0:
        raise ValueError(f"need hand and background crops to fit on, got {len(hand)} and {len(background)}")
    x = np.concatenate([hand, background])
    y = np.concatenate([np.ones(len(hand)), np.zeros(len(background))])
    mu, sd = x.mean(0), np.maximum(x.std(0), 1e-9)
    xn = (x - mu) / sd
    sample_w = np.where(y == 1, 0.5 / len(hand), 0.5 / len(background))  # sums to 1
    w, b = np.zeros(x.shape[1]), 0.0
    for _ in range(steps):
        p = 1.0 / (1.0 + np.exp(-np.clip(xn @ w + b, -50, 50)))
        g = (p - y) * sample_w
        w -= lr * (xn.T @ g + l2 * w)
        b -= lr * g.sum()
    w_raw = w / sd
    return tuple(float(v) for v in w_raw), float(b - w_raw @ mu)


def pick_threshold(hand: np.ndarray, background: np.ndarray) -> float:
    """The threshold on quality that maximises min(share of hand crops found, share of
    background crops rejected); of the interval that does, its midpoint (on separable
    crops: the middle of the gap, not its edge). hand (Nh,), background (Nb,) qualities."""
    hand, background = np.asarray(hand, np.float64), np.asarray(background, np.float64)
    values = np.unique(np.concatenate([hand, background]))
    cuts = np.concatenate([[values[0] - 1.0], (values[1:] + values[:-1]) / 2.0, [values[-1] + 1.0]])
    score = np.minimum((hand[None, :] >= cuts[:, None]).mean(1), (background[None, :] < cuts[:, None]).mean(1))
    best = np.flatnonzero(score == score.max())
    # The best cuts form runs; take the middle of the widest run's span.
    runs = np.split(best, np.flatnonzero(np.diff(best) > 1) + 1)
    run = max(runs, key=lambda r: cuts[r[-1]] - cuts[r[0]])
    return float((cuts[run[0]] + cuts[run[-1]]) / 2.0)


def presence_rates(hand: np.ndarray, background: np.ndarray, threshold: float) -> dict[str, float | int]:
    """Share of hand crops found and of background crops rejected at `threshold`:
    {"hand": Nh, "background": Nb, "hand_found": [0, 1], "background_rejected": [0, 1]}
    (NaN for an empty set)."""
    hand, background = np.asarray(hand, np.float64), np.asarray(background, np.float64)
    return {"hand": int(len(hand)), "background": int(len(background)),
            "hand_found": float((hand >= threshold).mean()) if len(hand) else float("nan"),
            "background_rejected": float((background < threshold).mean()) if len(background) else float("nan")}
