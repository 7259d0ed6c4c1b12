"""Data: the synthetic egocentric dual-view hand generator and loaders (docs/data.md).

Generator modules are numpy/OpenCV only: `hand_model` (skeleton, poses), `scenes`, `rig`,
the renderer (`render` over `raycast`, `hand_surface`, `crops`, `shading`, `backgrounds`,
`sensor`), `synth` (the on-disk sets) and `sheet`. The torch Datasets (`generated`,
`assemblyhands`, `pairs`, sharing `loading`) are imported from `adapter.data.datasets`, and
never from here, so that generation workers never import torch.
"""
