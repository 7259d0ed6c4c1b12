"""Model bundles (handpose/bundle.py) from a DetNet and its camera pair's rotation R
(`python -m adapter export`, adapter/export/cli.py).

The bundle's model.onnx is ONE graph for a batch of pairs: inputs view1, view2 (N, 3, 128,
128) float32 crops in [-0.5, 0.5] and mirrored (N,) float32 (1 where both crops were
mirrored, a left hand); outputs per view, in the frame of the crop the network saw, the
wrist-aligned joints in bone units (N, 21, 3), the heatmap maxima (N, 21) and the peaks in
crop px (N, 21, 2), and the fused joints in view 1's and view 2's frame (N, 21, 3), merged as
adapter.s2dhand.attention_merge(..., beta=inf, scale="rms") merges, with R (x2 = R @ x1) a
graph initializer and M R M (M = diag(-1, 1, 1)) for mirrored pairs. Un-mirroring and mm are
handpose.pose's job, shared with the torch path.

Before anything is written, ONNX Runtime must match torch on crops at hand (`parity`);
a bundle that fails is refused. Then the hand-presence rule behind every answer's
`hand_found` / `quality` is measured on the written graph (adapter/presence.py: hand and
background crops, real where ../shared has them, STB and synthetic always) and stored as
the manifest's `hand_presence`; the command prints its rates. The folder is written under a temporary name and renamed,
so a crash never leaves a half bundle. --precision int8 writes an ONNX Runtime static QDQ
quantisation (per-channel weights) calibrated on unlabeled headset crops; its change
against the fp32 graph is measured and recorded instead of the fp32 parity.

One job a module: `graph` (the torch module and its ONNX export), `crops` (the parity
checks' network inputs), `parity` (ONNX Runtime against torch), `int8` (calibration,
quantisation and its change), `sources` (what a bundle is made from: a project checkpoint or
a published one, and R), `write` (the bundle folder and its manifest), `cli` (the command).
"""
