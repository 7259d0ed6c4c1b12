"""adapter.distill (MediaPipe Hands as a teacher on the real crops) and the colour-camera
augmentation extras: the labelled crop set, its held-out frames, the fusion, a few steps."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from adapter import distill as ds
from adapter.augment import AugmentConfig, augment_batch
from adapter.data import real_pairs as rp
from adapter.errors import ConfigError
from handpose.geometry import axis_angle_to_matrix

HAVE_SHARED = rp.capture_npz().is_file() and rp.images_dir().is_dir()
needs_shared = pytest.mark.skipif(not HAVE_SHARED, reason=f"real capture not here: {rp.capture_npz()} / "
                                  f"{rp.images_dir()} (adapter.paths.shared_dir(); set S2DHAND_SHARED)")


def _hand(rng: np.random.Generator) -> np.ndarray:
    j = rng.normal(0.0, 30.0, (21, 3))
    return j - j[0]


# --------------------------------------------------------------------- fusion (no data needed)


def test_rotate_into_both_directions_and_fusion_of_consistent_views_is_the_own_view():
    rng = np.random.default_rng(0)
    own = _hand(rng)
    r = axis_angle_to_matrix(np.array([0.3, -1.1, 0.4]), 70.0)  # x_b = R x_a for the pair (0, 2)
    rots = {(0, 2): r}
    in_b = own @ r.T
    np.testing.assert_allclose(ds.rotate_into(in_b, rots, 2, 0), own, atol=1e-9)
    np.testing.assert_allclose(ds.rotate_into(own, rots, 0, 2), in_b, atol=1e-9)
    # Another view of the same hand at another scale: brought to the own bone, it agrees exactly.
    fused = ds.fuse_views(own, [ds.rotate_into(1.3 * in_b, rots, 2, 0)])
    np.testing.assert_allclose(fused, own, atol=1e-9)
    # A disagreeing view moves the label half way (plain mean of two views).
    other = _hand(rng)
    i, j = 0, 9
    other *= np.linalg.norm(own[j] - own[i]) / np.linalg.norm(other[j] - other[i])
    np.testing.assert_allclose(ds.fuse_views(own, [other]), 0.5 * (own + other), atol=1e-9)


def test_colour_extras_keep_geometry_and_change_the_image():
    g_args = (7,)
    x = torch.rand(4, 3, 32, 32) - 0.5
    uv, joints = torch.rand(4, 21, 2) * 32, torch.randn(4, 21, 3)
    base = AugmentConfig(grayscale_p=0.0, blur_p=0.0, noise_max=0.0)
    extra = AugmentConfig(grayscale_p=0.0, blur_p=0.0, noise_max=0.0, white_balance=0.3, gamma=(0.5, 2.0),
                          jpeg_p=1.0, jpeg_quality=(20, 20))
    a = augment_batch(x, uv, joints, torch.Generator().manual_seed(*g_args), base)
    b = augment_batch(x, uv, joints, torch.Generator().manual_seed(*g_args), extra)
    torch.testing.assert_close(a[1], b[1])  # the extras draw after the geometry: same labels
    torch.testing.assert_close(a[2], b[2])
    assert b[0].min() >= -0.5 and b[0].max() <= 0.5
    assert (a[0] - b[0]).abs().mean() > 0.01
    # A JPEG round trip alone stays close to its input but is not the identity.
    only_jpeg = AugmentConfig(**{**base.__dict__, "jpeg_p": 1.0, "jpeg_quality": (30, 30)})
    c = augment_batch(x, uv, joints, torch.Generator().manual_seed(*g_args), only_jpeg)
    diff = (a[0] - c[0]).abs().mean()
    assert 0.0 < diff < 0.2


# --------------------------------------------------------------------- the capture


@needs_shared
def test_teacher_crops_have_the_shapes_and_mediapipe_labels_in_its_joint_order():
    cfg = ds.DistillConfig(cams=(0, 2), train_frames=(0, 6), labels_3d="world")
    t = ds.teacher_crops(cfg)
    n = len(t.crops)
    assert n >= 6
    assert t.crops.images.shape == (n, 3, 128, 128) and t.crops.images.dtype == torch.uint8
    assert t.crops.uv.shape == (n, 21, 2) and t.crops.joints.shape == (n, 21, 3)
    cap = rp.load_capture()
    for i in range(n):
        c, f = int(t.cams[i]), int(t.frames[i])
        crop, affine = rp.crop_frame(cap, rp.images_dir(), c, f)
        np.testing.assert_array_equal(t.crops.images[i].numpy().transpose(1, 2, 0), crop)
        # 2D label: MediaPipe's landmarks mapped into the crop, joint for joint.
        np.testing.assert_allclose(t.crops.uv[i].numpy(), cap.uv[c, f] @ affine[:, :2].T + affine[:, 2], atol=1e-3)
        # 3D label ('world'): that camera's world landmarks, wrist-relative, in the same order.
        wf, w = rp.mediapipe_world(cap.path, c)
        np.testing.assert_allclose(t.crops.joints[i].numpy(), w[np.searchsorted(wf, f)], atol=1e-3)
    # The project's order (wrist, then thumb..little, base to tip): every tip lies farther
    # from the wrist than its finger's base, in the image and in 3D.
    j, uv = t.crops.joints.numpy(), t.crops.uv.numpy()
    for base in (1, 5, 9, 13, 17):
        assert (np.linalg.norm(j[:, base + 3], axis=-1) > np.linalg.norm(j[:, base], axis=-1)).mean() > 0.8
        assert (np.linalg.norm(uv[:, base + 3] - uv[:, 0], axis=-1)
                > np.linalg.norm(uv[:, base] - uv[:, 0], axis=-1)).mean() > 0.8


@needs_shared
def test_held_out_frames_never_enter_training(tmp_path):
    """Held-out frames' images are absent and their predictions are garbage in this copy
    of the capture: the labelled set and the fusion's rotations are those of the original."""
    first, end = 0, 45
    with np.load(rp.capture_npz()) as z:
        data = {k: z[k].copy() for k in z.files}
    rng = np.random.default_rng(1)
    data["img_landmarks_norm"][:, end:] = rng.uniform(0.0, 1.0, data["img_landmarks_norm"][:, end:].shape)
    for a, b in data["pairs"]:
        frames = data[f"pair_{a}_{b}_frames"]
        for v in (1, 2):
            w = data[f"pair_{a}_{b}_world_{v}"]
            w[frames >= end] = rng.normal(0.0, 500.0, w[frames >= end].shape)
    npz = tmp_path / "capture.npz"
    np.savez(npz, **data)
    images = tmp_path / "images"
    cap = rp.load_capture()
    for c in (0, 2):
        (images / cap.cams[c]).mkdir(parents=True)
        for f in range(first, end):
            src = rp.image_path(rp.images_dir(), cap.cams[c], f)
            if src.is_file():
                (images / cap.cams[c] / src.name).symlink_to(src)
    base = dict(cams=(0, 2), train_frames=(first, end), labels_3d="fused")
    full = ds.teacher_crops(ds.DistillConfig(**base))
    cut = ds.teacher_crops(ds.DistillConfig(**base, capture=str(npz), images=str(images)))
    assert set(full.frames.tolist()) <= set(range(first, end))
    np.testing.assert_array_equal(full.frames, cut.frames)
    torch.testing.assert_close(full.crops.images, cut.crops.images)
    torch.testing.assert_close(full.crops.uv, cut.crops.uv)
    torch.testing.assert_close(full.crops.joints, cut.crops.joints)
    np.testing.assert_allclose(full.rotations[(0, 2)], cut.rotations[(0, 2)], atol=1e-9)


@needs_shared
def test_bad_settings_are_refused():
    with pytest.raises(ConfigError, match="train-frames"):
        ds.teacher_crops(ds.DistillConfig(train_frames=(10, 5)))
    with pytest.raises(ConfigError, match="two or more"):
        ds.teacher_crops(ds.DistillConfig(cams=(1,), labels_3d="fused"))


@needs_shared
@pytest.mark.slow
def test_a_few_distillation_steps_lower_the_loss(tmp_path):
    cfg = ds.DistillConfig(out=str(tmp_path / "run"), cams=(0,), train_frames=(0, 40), labels_3d="world",
                           limit=16, epochs=4, batch_size=8, lr=1e-3, warmup_steps=1, augment=False, seed=0)
    record = ds.distill(cfg)
    losses = [h["loss"] for h in record["history"]]
    assert record["finished"] and record["crops"] == 16
    assert losses[-1] < losses[0]
    from adapter.checkpoint import read_checkpoint

    payload = read_checkpoint(record["checkpoint"])
    assert payload["distill_frames_trained"] == record["frames_trained"]
    assert max(record["frames_trained"]) < 40


def test_distill_settings_come_from_the_command_line():
    cfg, resume = ds.parse_args(["--cams", "0", "2", "--train-frames", "0", "40", "--labels-3d", "world",
                                 "--aug-jpeg-p", "0.5", "--aug-gamma", "0.8", "1.25", "--aug-white-balance", "0.1",
                                 "--resume"])
    assert resume
    assert cfg.cams == (0, 2) and cfg.train_frames == (0, 40) and cfg.labels_3d == "world"
    assert cfg.augmentation.jpeg_p == 0.5 and cfg.augmentation.gamma == (0.8, 1.25)
    assert cfg.augmentation.white_balance == 0.1 and cfg.augmentation.zoom == AugmentConfig().zoom
    assert cfg.precision == "auto" and cfg.device == "cpu"  # fp32 where bf16 is not native
    with pytest.raises(SystemExit):
        ds.parse_args(["--labels-3d", "triangulated"])
