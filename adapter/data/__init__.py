"""Data: the synthetic egocentric dual-view hand generator and loaders (docs/data.md).

Generator modules are numpy/OpenCV only (`hand_model`, `render`, `rig`, `synth`, `sheet`);
the torch Datasets live in `adapter.data.datasets` and are imported from there, so that
generation workers never import torch.
"""
