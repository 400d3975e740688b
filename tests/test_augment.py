"""Augmentations in the training step (slapjax.augment): flip mirrors the targets, every switch
off changes nothing, the image ops keep shapes, dtypes and ranges and follow the rng, and they
train under every `data.cache` mode."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import run_fixture

from slapjax import augment, checkpoints, geometry, train
from slapjax import config as cfg
from slapjax.sim import motion, render

ALL_ON = augment.Augment(flip=True, crop=True, color=True, roll=True)


def tiny_batch(lead=(3,), h=6, w=8, tasks=4, modes=2, seed=0):
    """A device batch of random values: images not square, so that H and W cannot swap."""
    rng = np.random.default_rng(seed)
    return {
        "image": jnp.asarray(rng.integers(0, 256, lead + (h, w, 3), dtype=np.uint8)),
        "target_mean": jnp.asarray(rng.normal(size=lead + (tasks, 3)), jnp.float32),
        "target_sigma": jnp.asarray(rng.uniform(0.02, 1, lead + (tasks,)), jnp.float32),
        "task_index": jnp.asarray(rng.integers(0, 9, lead + (tasks,)), jnp.int32),
        "pair_mask": jnp.asarray(rng.random(lead + (tasks,)) < 0.7),
        "target_modes": jnp.asarray(rng.normal(size=lead + (tasks, modes, 5)), jnp.float32),
        "target_mode_mask": jnp.asarray(rng.random(lead + (tasks, modes)) < 0.8),
    }


def assert_same(a: dict, b: dict, skip=()):
    assert set(a) == set(b)
    for k in a:
        if k not in skip:
            assert a[k].dtype == b[k].dtype, k
            np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)


# =============================================================================
# Flip
# =============================================================================


def test_flip_negates_each_targets_lateral_coordinate_and_nothing_else():
    batch = tiny_batch()
    which = jnp.asarray([True, False, True])
    out = augment.flip(batch, which)
    assert_same(out, batch, skip=("image", "target_mean", "target_modes"))
    image, mean, modes = (np.asarray(batch[k]) for k in ("image", "target_mean", "target_modes"))
    got_image, got_mean, got_modes = (
        np.asarray(out[k]) for k in ("image", "target_mean", "target_modes")
    )
    for i, flipped in enumerate(np.asarray(which)):
        np.testing.assert_array_equal(got_image[i], image[i, :, ::-1] if flipped else image[i])
        sign = -1.0 if flipped else 1.0
        # Every task's mean and every mode's mean: y negated, x and z (and the mode's weight
        # and σ) exactly as they were.
        np.testing.assert_array_equal(got_mean[i, :, 1], sign * mean[i, :, 1])
        np.testing.assert_array_equal(got_mean[i, :, [0, 2]], mean[i, :, [0, 2]])
        np.testing.assert_array_equal(got_modes[i, ..., 2], sign * modes[i, ..., 2])
        np.testing.assert_array_equal(got_modes[i, ..., [0, 1, 3, 4]], modes[i, ..., [0, 1, 3, 4]])
    # Twice is the identity, bit for bit.
    assert_same(augment.flip(out, which), batch)


def test_flip_through_the_switch_pairs_each_mirrored_image_with_its_targets():
    batch = tiny_batch(lead=(2, 16))  # [accum, B] micro-batches
    out = augment.Augment(flip=True)(batch, jax.random.key(4))
    image, got = np.asarray(batch["image"]), np.asarray(out["image"])
    mirrored = np.all(got == image[..., ::-1, :], axis=(-3, -2, -1))
    kept = np.all(got == image, axis=(-3, -2, -1))
    assert np.all(mirrored ^ kept)  # random images: never both
    assert 0 < mirrored.sum() < mirrored.size  # p = 1/2 over 32 images
    negated = np.all(np.asarray(out["target_mean"])[..., 1] == -batch["target_mean"][..., 1], -1)
    np.testing.assert_array_equal(negated, mirrored)
    assert_same(out, batch, skip=("image", "target_mean", "target_modes"))


def test_mirroring_the_world_is_the_image_flip_and_the_negated_lateral_coordinate():
    """The geometry behind the flip: reflect the world through the vertical plane that holds
    a level camera's viewing direction; every point's ego y changes sign (x, z stay) and its
    image column mirrors about the image centre (the row stays)."""
    size = 64
    K = render.intrinsics(size)
    rng = np.random.default_rng(1)
    for yaw, pitch in [(0.3, 0.4), (-2.0, 0.1), (2.9, 0.7)]:
        R = motion.camera_rotation(yaw, pitch, 0.0)
        c = np.array([1.0, -0.5, 1.6])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, c
        origin, ego_yaw = geometry.ego_frame(T)
        points = c + R @ np.array([0.0, 0.0, 3.0]) + rng.normal(scale=0.8, size=(20, 3))
        left = geometry.yaw_matrix(ego_yaw)[:, 1]  # ego +y in the world
        mirrored = points - 2 * ((points - c) @ left)[:, None] * left
        ego, ego_m = (geometry.world_to_ego(p, origin, ego_yaw) for p in (points, mirrored))
        np.testing.assert_allclose(ego_m[:, 1], -ego[:, 1], atol=1e-12)
        np.testing.assert_allclose(ego_m[:, [0, 2]], ego[:, [0, 2]], atol=1e-12)

        uv, uv_m = (pixels(p, R, c, K) for p in (points, mirrored))
        # Column u (pixel centres at j + 0.5) -> size - u: the array flip j -> size - 1 - j.
        np.testing.assert_allclose(uv_m[:, 0], size - uv[:, 0], atol=1e-9)
        np.testing.assert_allclose(uv_m[:, 1], uv[:, 1], atol=1e-9)


def pixels(points, R, c, K):
    """Pinhole pixel coordinates (u, v) [N, 2] of world points seen by camera (R, c)."""
    uv = ((points - c) @ R) @ K.T  # world -> camera -> image
    return uv[:, :2] / uv[:, 2:]


def test_roll_leaves_the_ego_frame_and_so_the_targets():
    """Why roll keeps the targets: the ego frame is the camera centre and the heading of the
    optical axis, and a rotation about that axis changes neither."""
    c = np.array([0.5, 2.0, 1.5])
    for yaw, pitch in [(0.3, 0.4), (-2.0, 0.1), (2.9, 1.2)]:
        frames = []
        for roll in (0.0, np.radians(5.0), np.radians(-8.0)):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = motion.camera_rotation(yaw, pitch, roll), c
            frames.append(geometry.ego_frame(T))
        for origin, ego_yaw in frames[1:]:
            np.testing.assert_allclose(origin, frames[0][0], atol=1e-12)
            np.testing.assert_allclose(ego_yaw, frames[0][1], atol=1e-12)


# =============================================================================
# Switches off, shapes, ranges, determinism
# =============================================================================


def test_every_switch_off_is_the_identity():
    # The experiments' default: no augmentation object at all, so the step traces no op.
    for name in ("base", "synthetic", "smoke"):
        assert augment.from_config(cfg.load_experiment(name)) is None
    batch = tiny_batch()
    assert augment.Augment()(batch, jax.random.key(0)) is batch
    # Each image op at zero strength is the identity, bit for bit, through its own arithmetic.
    rng = jax.random.key(2)
    for zero in (
        augment.Augment(crop=True, crop_min_scale=1.0),
        augment.Augment(roll=True, roll_degrees=0.0),
        augment.Augment(color=True, color_strength=0.0),
        augment.Augment(
            crop=True,
            roll=True,
            color=True,
            crop_min_scale=1.0,
            roll_degrees=0.0,
            color_strength=0.0,
        ),  # fmt: skip
    ):
        assert_same(zero(batch, rng), batch)


@pytest.mark.parametrize("on", ["crop", "roll", "color", "all"])
def test_image_ops_keep_shapes_dtypes_ranges_and_follow_the_rng(on):
    batch = tiny_batch(lead=(2, 4), h=16, w=16)
    aug = ALL_ON if on == "all" else augment.Augment(**{on: True})
    fn = jax.jit(aug.__call__)
    out = fn(batch, jax.random.key(7))
    for k in batch:
        assert out[k].shape == batch[k].shape and out[k].dtype == batch[k].dtype, k
    image = np.asarray(out["image"])
    assert image.dtype == np.uint8  # and so within [0, 255]
    assert not np.array_equal(image, np.asarray(batch["image"]))
    skip = ("image", "target_mean", "target_modes") if on == "all" else ("image",)
    assert_same(out, batch, skip=skip)  # targets stay unless flipped
    # The same rng: the same bits; another: other images.
    assert_same(fn(batch, jax.random.key(7)), out)
    assert not np.array_equal(np.asarray(fn(batch, jax.random.key(8))["image"]), image)


def test_warp_moves_content_as_its_parameters_say():
    image = np.random.default_rng(3).integers(0, 256, (1, 9, 9, 3), dtype=np.uint8)
    one = jnp.ones((1,))
    # A quarter turn of a square image (zoom 1 / (|cos| + |sin|) = 1): np.rot90, the content
    # turned counter-clockwise on screen.
    turned = augment.warp(jnp.asarray(image), one, jnp.zeros((1, 2)), one * (np.pi / 2))
    np.testing.assert_array_equal(np.asarray(turned)[0], np.rot90(image[0]))
    # A window of a third of the side at the image's right-bottom corner, on a ramp image
    # (value = 20 x column + row): it reads inside columns and rows [5.5, 8.5] only (pixel
    # centres at integers; the image spans [-0.5, 8.5]), centred on pixel (7, 7).
    ramp = (20 * np.arange(9)[None, :] + np.arange(9)[:, None]).astype(np.uint8)
    ramp = np.repeat(ramp[None, ..., None], 3, -1)
    crop = augment.warp(jnp.asarray(ramp), one / 3, jnp.full((1, 2), 1 / 3), jnp.zeros((1,)))
    crop = np.asarray(crop)[0, ..., 0].astype(int)
    assert crop.min() >= 21 * 5.5 and crop.max() <= 21 * 8
    np.testing.assert_array_equal(crop[4, 4], 20 * 7 + 7)  # the window's centre pixel
    assert np.all(np.diff(crop, axis=1) >= 0) and np.all(np.diff(crop, axis=0) >= 0)


def test_color_keeps_a_grey_image_grey_and_orders_brightness():
    grey = jnp.full((4, 5, 5, 3), 100, jnp.uint8)
    out = np.asarray(augment.color_jitter(grey, jax.random.key(0), 0.3))
    assert np.all(out == out[..., :1])  # saturation and contrast leave grey alone
    assert np.all((out >= 70) & (out <= 130))  # brightness within 1 ± 0.3
    assert len(np.unique(out[:, 0, 0, 0])) > 1  # per image


def test_config_fields_are_checked_and_old_runs_resume_without_them(tmp_path):
    with pytest.raises(cfg.ConfigError, match=r"augment\.crop_min_scale"):
        cfg.load_experiment("base", None, ["augment.crop_min_scale=0"])
    with pytest.raises(cfg.ConfigError, match=r"augment\.roll_degrees"):
        cfg.load_experiment("base", None, ["augment.roll_degrees=90"])
    config = cfg.load_experiment("base", None, ["augment.flip=true"])
    assert augment.from_config(config).names == ("flip",)
    # A run folder written before the group existed: resuming with it all off changes nothing.
    old = cfg.load_experiment("base").to_dict()
    del old["augment"]
    (tmp_path / "config.json").write_text(json.dumps(old))
    assert checkpoints.config_changes(cfg.load_experiment("base"), tmp_path) == {}
    with pytest.raises(checkpoints.RunError, match=r"augment\.flip \(absent\) -> true"):
        checkpoints.config_changes(config, tmp_path)


# =============================================================================
# In training
# =============================================================================

ALL_SWITCHES = ("augment.flip=true", "augment.crop=true", "augment.color=true", "augment.roll=true")


def head_leaves(workdir):
    _, _, params = checkpoints.load_params(str(workdir))
    return [np.asarray(x) for x in jax.tree.leaves(params["head"])]


@pytest.mark.parametrize("cache", ["none", "host", "device"])
def test_every_cache_mode_feeds_its_images_through_the_augmentation(
    tfds_dir, tmp_path, monkeypatch, cache
):
    seen = []
    original = augment.Augment.__call__

    def recording(self, batch, rng):
        seen.append((self.names, batch["image"].shape, batch["image"].dtype))
        return original(self, batch, rng)

    monkeypatch.setattr(augment.Augment, "__call__", recording)
    config = run_fixture.smoke_config(
        tfds_dir, "train.epochs=1", f"data.cache={cache}", *ALL_SWITCHES
    )
    final = train.train_and_evaluate(config, str(tmp_path), stop_after=2, progress=False)
    assert np.isfinite(final["loss"])
    # Traced once, in the update, on the step's whole batch of images.
    assert seen == [(("flip", "color", "crop", "roll"), (8, 32, 32, 3), jnp.uint8)]


def test_augmented_training_resumes_exactly(tfds_dir, tmp_path):
    config = run_fixture.smoke_config(
        tfds_dir, "train.epochs=1", "train.checkpoint_every=2", *ALL_SWITCHES
    )
    plain = run_fixture.smoke_config(tfds_dir, "train.epochs=1", "train.checkpoint_every=2")
    whole, split = tmp_path / "whole", tmp_path / "split"
    train.train_and_evaluate(config, str(whole), stop_after=4, progress=False)
    train.train_and_evaluate(plain, str(tmp_path / "plain"), stop_after=4, progress=False)
    # "Killed" after 3 steps: resumed from step 2, steps 3 and 4 are redone.
    train.train_and_evaluate(config, str(split), stop_after=3, progress=False)
    shutil.rmtree(split / "checkpoints" / "3")
    train.train_and_evaluate(config, str(split), stop_after=2, progress=False)
    for a, b in zip(head_leaves(whole), head_leaves(split), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)
    # The augmentation changed the training (the same data and seed otherwise).
    moved = [
        np.abs(a - b).max()
        for a, b in zip(head_leaves(whole), head_leaves(tmp_path / "plain"), strict=True)
    ]
    assert max(moved) > 1e-4


def test_cached_embeddings_say_augmentation_is_off(tfds_dir, tmp_path, capsys):
    config = run_fixture.smoke_config(
        tfds_dir, "train.epochs=1", "model.train_vision=false", "augment.flip=true"
    )
    train.train_and_evaluate(config, str(tmp_path / "frozen"), stop_after=1, progress=False)
    err = capsys.readouterr().err
    assert "augment: flip not applied: E_V is frozen" in err
