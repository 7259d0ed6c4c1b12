"""DetNet: the single-view 3D hand estimator S2DHand adapts (after Zhou et al., CVPR 2020).

One code path, two sizes (`DetNetConfig`): the faithful trunk, whose parameter names and
shapes are those of the published S2DHand checkpoints (so `load_reference_checkpoint` can
import them), and a light trunk cheap enough to train on two CPU cores.

Trunk: 7x7 stride-2 stem (no max-pool after it), block1 (bottlenecks), `pool` (one
stride-2 bottleneck with a max-pool shortcut), block2 and block3 with dilation instead of
stride so the map stays 32x32, and a 3x3 `squeeze`. Then a 2-channel coordinate tile and
three heads in sequence, each seeing the previous heads' outputs: heatmaps H (21, sigmoid),
delta maps D (21x3, bone directions), location maps L (21x3, root-relative joints divided by
the 0 -> 9 bone). Joint j = L_j averaged over the map weighted by H_j (`readout` "weighted",
the default) or read at the argmax of H_j ("argmax", the paper's); its confidence = max(H_j),
its 2D peak the argmax cell either way. The weighted read-out is this project's departure from
the paper, chosen by measurement with no training involved (lower errors on held-out real
frames, the STB pair and synthetic headset crops; measured: docs/results/readout.md, written by
`python -m diagnostics.readout`): the heatmap peak of these models is often cells off the joint,
while the location maps are right near it, and a wrong argmax reads an untrained value.
Parameter names are part of the checkpoint format: renaming a module is a breaking change.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal, NamedTuple

import torch
from torch import nn

from handpose.crop import HEATMAP_SIZE, INPUT_SIZE
from handpose.skeleton import NUM_JOINTS

TrunkName = Literal["faithful", "light"]
ReadoutName = Literal["weighted", "argmax"]
READOUTS = ("weighted", "argmax")


@dataclass(frozen=True)
class DetNetConfig:
    """Sizes of one DetNet. `widths` are the bottleneck widths of block1, pool, block2,
    block3 (each block's output is 4x its width); `depths` their numbers of blocks."""

    trunk: TrunkName = "faithful"
    stem: int = 64
    widths: tuple[int, int, int, int] = (64, 64, 128, 256)
    depths: tuple[int, int, int, int] = (2, 1, 4, 6)
    dilations: tuple[int, int] = (2, 4)  # block2, block3
    squeeze: int = 256
    head: int = 256
    root: int = 0  # joint the location maps are relative to (ckp_detnet_68 uses 9)
    readout: ReadoutName = "weighted"  # how joints are read from the maps (module docstring)

    def __post_init__(self):
        if self.readout not in READOUTS:
            raise ValueError(f"unknown read-out {self.readout!r}; expected one of {READOUTS}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> DetNetConfig:
        d = dict(d)
        # Configurations written before the read-out was a setting were trained, measured and
        # exported with the argmax read-out; they keep it.
        d.setdefault("readout", "argmax")
        for key in ("widths", "depths", "dilations"):
            if key in d:
                d[key] = tuple(d[key])
        return cls(**d)


FAITHFUL = DetNetConfig()
# About a tenth of the faithful one's multiply-accumulates and parameters per 128x128 image
# (measured: bench/results/detnet.json, python -m bench.bench_detnet): the same depths at 5/16
# of the width, and a narrower squeeze and heads, since the three 3x3 head convolutions at
# 32x32 would otherwise cost as much as the trunk.
LIGHT = DetNetConfig(trunk="light", stem=32, widths=(20, 20, 40, 80), squeeze=96, head=64)


def config_for(trunk: TrunkName) -> DetNetConfig:
    """The configuration of a named trunk size."""
    try:
        return {"faithful": FAITHFUL, "light": LIGHT}[trunk]
    except KeyError:
        raise ValueError(f"unknown trunk {trunk!r}; expected 'faithful' or 'light'") from None


class Bottleneck(nn.Module):
    """1x1 -> 3x3 (stride, dilation) -> 1x1 (4x width), post-activation, projection shortcut
    (`shortcut.0` conv, `shortcut.1` BN) when the channel count changes, a 1x1 max-pool
    (plain subsampling, as the reference does) when only the resolution does."""

    def __init__(self, cin: int, width: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        cout = 4 * width
        self.conv1 = nn.Conv2d(cin, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride, padding=dilation, dilation=dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, cout, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        if cin != cout:
            self.shortcut = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
        elif stride != 1:
            self.shortcut = nn.MaxPool2d(1, stride)
        else:
            self.shortcut = nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return self.relu(y + self.shortcut(x))


def _stage(cin: int, width: int, depth: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    blocks = [Bottleneck(cin, width, stride, dilation)]
    blocks += [Bottleneck(4 * width, width, 1, dilation) for _ in range(depth - 1)]
    return nn.Sequential(*blocks)


class Trunk(nn.Module):
    """ResNet-50-style feature extractor: (B, 3, 128, 128) -> (B, squeeze, 32, 32)."""

    def __init__(self, cfg: DetNetConfig):
        super().__init__()
        w1, wp, w2, w3 = cfg.widths
        d1, dp, d2, d3 = cfg.depths
        self.conv1 = nn.Conv2d(3, cfg.stem, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(cfg.stem)
        self.relu = nn.ReLU(inplace=True)
        self.block1 = _stage(cfg.stem, w1, d1)
        self.pool = _stage(4 * w1, wp, dp, stride=2)
        self.block2 = _stage(4 * wp, w2, d2, dilation=cfg.dilations[0])
        self.block3 = _stage(4 * w2, w3, d3, dilation=cfg.dilations[1])
        self.squeeze = nn.Sequential(nn.Conv2d(4 * w3, cfg.squeeze, 3, padding=1, bias=False),
                                     nn.BatchNorm2d(cfg.squeeze), nn.ReLU(inplace=True))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.relu(self.bn1(self.conv1(x)))
        return self.squeeze(self.block3(self.block2(self.pool(self.block1(x)))))


class Head(nn.Module):
    """3x3 conv + BN + ReLU (`project`), then a 1x1 conv with bias (`prediction`)."""

    def __init__(self, cin: int, hidden: int, cout: int):
        super().__init__()
        self.project = nn.Sequential(nn.Conv2d(cin, hidden, 3, padding=1, bias=False),
                                     nn.BatchNorm2d(hidden), nn.ReLU(inplace=True))
        self.prediction = nn.Conv2d(hidden, cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.prediction(self.project(x))


class DetNetOutput(NamedTuple):
    """Everything one forward pass gives. Shapes for a batch of B crops:
    heatmaps (B, 21, 32, 32) in [0, 1]; delta (B, 21, 3, 32, 32); location (B, 21, 3, 32, 32);
    joints (B, 21, 3) root-relative and divided by the 0 -> 9 bone (scale-free);
    confidence (B, 21) = max of each heatmap; peaks (B, 21, 2) heatmap cell (col, row)."""

    heatmaps: torch.Tensor
    delta: torch.Tensor
    location: torch.Tensor
    joints: torch.Tensor
    confidence: torch.Tensor
    peaks: torch.Tensor


def coordinate_tile(batch: int, size: int = HEATMAP_SIZE, device=None, dtype=None) -> torch.Tensor:
    """(B, 2, size, size): channel 0 = x in [-1, 1] along columns, channel 1 = y along rows."""
    lin = torch.linspace(-1.0, 1.0, size, device=device, dtype=dtype)
    yy, xx = torch.meshgrid(lin, lin, indexing="ij")
    return torch.stack([xx, yy]).expand(batch, 2, size, size)


def read_joints(heatmaps: torch.Tensor, location: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Read each joint's location map at its heatmap argmax.

    heatmaps (B, J, S, S), location (B, J, 3, S, S) -> joints (B, J, 3), confidence (B, J),
    peaks (B, J, 2) as (col, row) heatmap cells.
    """
    b, j, s, _ = heatmaps.shape
    confidence, index = heatmaps.reshape(b, j, s * s).max(-1)
    peaks = torch.stack([index % s, torch.div(index, s, rounding_mode="floor")], -1)
    return _gather(location, index), confidence, peaks


def read_at_cells(location: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """Read each joint's location map at a given cell (a diagnosis's true cell, say).

    location (B, J, 3, S, S), cells (B, J, 2) integer (col, row) heatmap cells, clamped
    to the map -> joints (B, J, 3).
    """
    s = location.shape[-1]
    cells = cells.long().clamp(0, s - 1)
    return _gather(location, cells[..., 1] * s + cells[..., 0])


def read_weighted(heatmaps: torch.Tensor, location: torch.Tensor) -> torch.Tensor:
    """Each joint's location maps averaged over the map, weighted by its heatmap (a soft
    read-out a wrong argmax cannot throw off by whole cells; DetNet's default, `readout`).

    heatmaps (B, J, S, S) >= 0, location (B, J, 3, S, S) -> joints (B, J, 3).
    """
    w = heatmaps / heatmaps.sum((-2, -1), keepdim=True).clamp(min=1e-12)
    return (location * w[:, :, None]).sum((-2, -1))


def read_local(heatmaps: torch.Tensor, location: torch.Tensor, radius: int = 2) -> torch.Tensor:
    """Each joint's location maps averaged over a (2 radius + 1)^2 window around its heatmap
    argmax, weighted by the heatmap there (between read_joints, radius 0, and read_weighted,
    the whole map: it keeps a second blob elsewhere on the map out of the average).

    heatmaps (B, J, S, S) >= 0, location (B, J, 3, S, S) -> joints (B, J, 3).
    """
    b, j, s, _ = heatmaps.shape
    index = heatmaps.reshape(b, j, s * s).argmax(-1)
    col, row = index % s, torch.div(index, s, rounding_mode="floor")
    grid = torch.arange(s, device=heatmaps.device)
    near_col = (grid[None, None, :] - col[..., None]).abs() <= radius  # (B, J, S) over columns
    near_row = (grid[None, None, :] - row[..., None]).abs() <= radius  # over rows
    window = near_row[..., :, None] & near_col[..., None, :]
    return read_weighted(heatmaps * window.to(heatmaps.dtype), location)


def _gather(location: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """location (B, J, 3, S, S) at flat cell indices (B, J) -> (B, J, 3)."""
    b, j, _, s, _ = location.shape
    loc = location.reshape(b, j, 3, s * s)
    return torch.gather(loc, 3, index[:, :, None, None].expand(b, j, 3, 1)).squeeze(-1)


class DetNet(nn.Module):
    """(B, 3, 128, 128) float crops in [-0.5, 0.5] -> `DetNetOutput`."""

    def __init__(self, cfg: DetNetConfig = FAITHFUL):
        super().__init__()
        self.cfg = cfg
        j = NUM_JOINTS
        self.resnet50 = Trunk(cfg)
        self.hmap_0 = Head(cfg.squeeze + 2, cfg.head, j)
        self.dmap_0 = Head(cfg.squeeze + 2 + j, cfg.head, 3 * j)
        self.lmap_0 = Head(cfg.squeeze + 2 + 4 * j, cfg.head, 3 * j)

    def forward(self, x: torch.Tensor) -> DetNetOutput:
        feats = self.resnet50(x)
        b, _, s, _ = feats.shape
        feats = torch.cat([feats, coordinate_tile(b, s, feats.device, feats.dtype)], 1)
        h = torch.sigmoid(self.hmap_0(feats))
        d = self.dmap_0(torch.cat([feats, h], 1))
        loc = self.lmap_0(torch.cat([feats, h, d], 1))
        d = d.reshape(b, NUM_JOINTS, 3, s, s)
        loc = loc.reshape(b, NUM_JOINTS, 3, s, s)
        joints, confidence, peaks = read_joints(h, loc)
        if self.cfg.readout == "weighted":
            joints = read_weighted(h, loc)
        return DetNetOutput(h, d, loc, joints, confidence, peaks)


def build_detnet(trunk: TrunkName = "light") -> DetNet:
    """A freshly initialised DetNet of the named size."""
    return DetNet(config_for(trunk))


# --- Published S2DHand checkpoints -------------------------------------------------------

def strip_module_prefix(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Remove the `module.` prefix DataParallel adds to every key (if all keys have it)."""
    keys = list(state)
    if keys and all(k.startswith("module.") for k in keys):
        return {k[len("module."):]: v for k, v in state.items()}
    return dict(state)


def check_state_dict(model: nn.Module, state: Mapping[str, torch.Tensor]) -> None:
    """Raise ValueError naming the first missing, unexpected or wrongly shaped key."""
    expected = model.state_dict()
    for key, tensor in expected.items():
        if key not in state:
            raise ValueError(f"checkpoint is missing {key!r} (expected shape {tuple(tensor.shape)})")
        got = tuple(torch.as_tensor(state[key]).shape)
        if got != tuple(tensor.shape):
            raise ValueError(f"checkpoint entry {key!r} has shape {got}, expected {tuple(tensor.shape)}")
    for key in state:
        if key not in expected:
            raise ValueError(f"checkpoint has unexpected entry {key!r}")


def load_reference_state_dict(state: Mapping[str, torch.Tensor], root: int = 0,
                              readout: ReadoutName = "argmax") -> DetNet:
    """A faithful DetNet holding a published S2DHand state dict (plain dict of tensors,
    optionally `module.`-prefixed). `root`: the joint its location maps are relative to
    (0 for ckp_detnet_37, 9 for ckp_detnet_68); record it, wrist-align outputs downstream.
    `readout`: "argmax", as the published models were evaluated, unless told otherwise."""
    state = strip_module_prefix(state)
    model = DetNet(DetNetConfig(root=root, readout=readout))
    check_state_dict(model, state)
    model.load_state_dict(state, strict=True)
    return model


def load_reference_checkpoint(path: str | Path, root: int = 0, readout: ReadoutName = "argmax") -> DetNet:
    """Import a published S2DHand checkpoint file (`torch.save`d state dict)."""
    try:
        state = torch.load(Path(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt or non-torch file: say which file
        raise ValueError(f"cannot read checkpoint {path}: {exc}") from exc
    if not isinstance(state, Mapping):
        raise ValueError(f"{path}: expected a state dict, got {type(state).__name__}")
    return load_reference_state_dict(state, root, readout)


def count_macs(model: nn.Module, size: int = INPUT_SIZE) -> int:
    """Multiply-accumulates of one forward pass on one (3, size, size) image (convs only)."""
    macs = 0

    def hook(mod: nn.Conv2d, _inp, out):
        nonlocal macs
        kh, kw = mod.kernel_size
        macs += out.numel() * (mod.in_channels // mod.groups) * kh * kw

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, nn.Conv2d)]
    was_training = model.training
    model.eval()
    with torch.no_grad():
        model(torch.zeros(1, 3, size, size))
    model.train(was_training)
    for h in handles:
        h.remove()
    return macs
