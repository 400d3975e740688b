"""Image augmentations in the training step: flip, random resized crop, colour jitter, roll.

    augment = augment.from_config(config)       # None when every switch is off
    batch = augment(batch, rng)                  # inside the jitted update, on the device batch

They run inside `train_step.make_update` on the batch the step is given, after it is on the
devices, so they apply whatever `data.cache` holds the images (grain, the host cache or the
device cache, where a grain map would never run). Their random numbers come from the step's
rng (`fold_in(rng, step)`, then `fold_in(.., AUGMENT_STREAM)`), so a resumed run augments
exactly as an uninterrupted one, and the text rephrasing draws stay what they were without
augmentation. Every switch is off by default, and with all of them off the step is the
program it was before they existed (no op is traced).

What each one means for the targets, which live in the image's ego frame (x forward, y left,
z up; origin the camera centre; `geometry.ego_frame`):

* **flip** (`augment.flip`): with probability 1/2 an image is mirrored left-right and every
  target of that image (each task's `target_mean` and each of its `target_modes`) has its
  lateral coordinate y negated. Mirroring the image is mirroring the world through the
  vertical plane that holds the viewing direction (for a level camera: the image's x axis is
  -y of the ego frame), so forward and up stay, left becomes right, and σ and the mode
  weights do not change. The mirrored kitchen is another plausible kitchen.
* **crop** (`augment.crop`, `crop_min_scale`): a random square window of side s × the image
  (s² uniform in [crop_min_scale, 1], anywhere inside the image), resized back to the input
  (bilinear). The camera has not moved, only its field of view narrowed, so the targets stay.
  (An off-centre window is, to first order, a small turn of the camera whose target would
  turn with it; at these scales that is at most a few degrees, and it is left as noise.)
* **color** (`augment.color`, `color_strength` = c): brightness, contrast and saturation each
  scaled by a factor uniform in [1 - c, 1 + c]. Hue is kept: the synthetic kitchens' stations
  are told apart by colour, and their captions name it. Targets stay.
* **roll** (`augment.roll`, `roll_degrees` = r): the image rotated about the optical axis by
  an angle uniform in [-r, r], zoomed in by 1 / (|cos a| + |sin a|) so that no corner falls
  outside the frame. The ego frame keeps the camera centre and the heading of the optical
  axis and drops pitch and roll, and a rotation about the optical axis changes neither, so
  the targets stay exactly as they are: a level view and a rolled one of the same pose share
  one answer, which is what the augmentation teaches.

With E_V frozen the trainer caches image embeddings once (`train.CachedImages`): there is no
image in the step to augment, so the trainer says so (`cached_notice`) and trains without.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

# fold_in constant that separates the augmentation's random numbers from the step's others.
AUGMENT_STREAM = 0x6175  # "au"

# The config group (`config.augment`) and its defaults: every switch off.
DEFAULTS = dict(
    flip=False,  # mirror left-right (p = 1/2), lateral target coordinate negated
    crop=False,  # random resized square crop, resized back to the input
    crop_min_scale=0.8,  # smallest crop area, as a fraction of the image (side >= 0.89)
    color=False,  # brightness, contrast and saturation jitter
    color_strength=0.3,  # each factor uniform in [1 - c, 1 + c]
    roll=False,  # rotation about the optical axis; the targets do not change
    roll_degrees=5.0,  # angle uniform in [-r, r]
)


def config_group() -> dict:
    """A fresh copy of `DEFAULTS`, for `experiments/base.py`'s `c.augment`."""
    return dict(DEFAULTS)


@dataclasses.dataclass(frozen=True)
class Augment:
    """The switched-on augmentations; `__call__(batch, rng)` applies them to a device batch."""

    flip: bool = False
    crop: bool = False
    crop_min_scale: float = DEFAULTS["crop_min_scale"]
    color: bool = False
    color_strength: float = DEFAULTS["color_strength"]
    roll: bool = False
    roll_degrees: float = DEFAULTS["roll_degrees"]

    @property
    def names(self) -> tuple[str, ...]:
        """The switches that are on, in the order they are applied."""
        return tuple(n for n in ("flip", "color", "crop", "roll") if getattr(self, n))

    def __call__(self, batch: dict, rng) -> dict:
        """`batch` with its images (uint8 [..., H, W, 3]) augmented and, for flips, its targets
        mirrored; leading dims are any (a [B] batch or [accum, B] micro-batches)."""
        if not self.names:
            return batch
        lead = batch["image"].shape[:-3]
        k_warp, k_color, k_flip = jax.random.split(rng, 3)
        out = dict(batch)
        if self.flip:
            out = flip(out, jax.random.bernoulli(k_flip, 0.5, lead))
        # The resampling last: XLA CPU fuses its gathers into whatever reads them and then
        # recomputes them (colour after the crop ran 10x slower than both alone). Flip and
        # colour commute with it in distribution (its draws are mirror-symmetric; brightness
        # and saturation are per pixel; contrast's mean is the whole image's, not the crop's).
        if self.color:
            out["image"] = color_jitter(out["image"], k_color, self.color_strength)
        if self.crop or self.roll:
            scale, offset, angle = warp_params(
                k_warp,
                lead,
                crop_min_scale=self.crop_min_scale if self.crop else 1.0,
                roll_degrees=self.roll_degrees if self.roll else 0.0,
            )
            out["image"] = warp(out["image"], scale, offset, angle)
        return out


def from_config(config) -> Augment | None:
    """The `config.augment` group as an `Augment`, or None when it is absent or all off."""
    group = config.get("augment")
    if group is None:
        return None
    fields = {f.name for f in dataclasses.fields(Augment)}
    augment = Augment(**{k: v for k, v in dict(group).items() if k in fields})
    return augment if augment.names else None


def cached_notice(augment: Augment) -> str:
    """What the trainer says when E_V is frozen and the image embeddings are cached."""
    return (
        f"augment: {', '.join(augment.names)} not applied: E_V is frozen, so the image "
        "embeddings are computed once and cached, and the step has no image to augment"
    )


# =============================================================================
# Flip
# =============================================================================


def flip(batch: dict, which) -> dict:
    """Mirrors the images where `which` (bool, the images' leading shape) is True, and negates
    the lateral (ego y) coordinate of each of their targets: `target_mean` [..., T, 3] and,
    when present, the means in `target_modes` [..., T, K, 5] (weight, x, y, z, σ). Every other
    field is returned as it is. Flipping twice is the identity."""
    out = dict(batch)
    image = batch["image"]
    mirrored = jnp.flip(image, axis=-2)  # [..., H, W, 3]: W is the image's left-right axis
    out["image"] = jnp.where(which[..., None, None, None], mirrored, image)
    mean = batch["target_mean"]
    sign = jnp.where(which, -1.0, 1.0).astype(mean.dtype)
    out["target_mean"] = mean.at[..., 1].multiply(sign[..., None])
    if "target_modes" in batch:
        modes = batch["target_modes"]
        out["target_modes"] = modes.at[..., 2].multiply(sign[..., None, None].astype(modes.dtype))
    return out


# =============================================================================
# Crop and roll: one affine resampling
# =============================================================================


def warp_params(rng, lead: tuple, *, crop_min_scale: float, roll_degrees: float):
    """Per image: the crop's side fraction s [lead], its centre's offset from the image centre
    [lead, 2] (as a fraction of the image size, (x, y)) and the roll angle [lead] (radians).

    s² is uniform in [crop_min_scale, 1] (the crop's area); the offset is uniform over the
    positions that keep the window inside the image; the angle is uniform in ±roll_degrees.
    """
    k_scale, k_offset, k_angle = jax.random.split(rng, 3)
    area = jax.random.uniform(k_scale, lead, minval=crop_min_scale, maxval=1.0)
    scale = jnp.sqrt(area)
    offset = jax.random.uniform(k_offset, lead + (2,), minval=-1.0, maxval=1.0)
    offset = offset * ((1.0 - scale) / 2.0)[..., None]
    limit = math.radians(roll_degrees)
    angle = jax.random.uniform(k_angle, lead, minval=-limit, maxval=limit)
    return scale, offset, angle


def warp(images, scale, offset, angle):
    """uint8 images [..., H, W, 3] resampled (bilinear) through one affine map per image: the
    window of side `scale` at `offset` (fractions of the image), turned by `angle` about its
    centre and zoomed in by 1 / (|cos| + |sin|) so that the turned window stays inside it.

    An output pixel at (x, y) from the image centre reads the input at
    centre + offset + scale * zoom * R(angle) (x, y); a positive angle turns the content
    counter-clockwise on screen (x right, y down), as a camera rolled clockwise sees it.
    Same shape and dtype out; values stay in [0, 255].
    """
    shape = images.shape
    h, w = shape[-3], shape[-2]
    flat = images.reshape((-1, h, w, 3)).astype(jnp.float32)
    scale, angle = scale.reshape(-1), angle.reshape(-1)
    offset = offset.reshape(-1, 2)
    zoom = 1.0 / (jnp.abs(jnp.cos(angle)) + jnp.abs(jnp.sin(angle)))
    # Pixel centres at integer coordinates; the image centre at ((w - 1) / 2, (h - 1) / 2).
    ys, xs = jnp.meshgrid(
        jnp.arange(h, dtype=jnp.float32) - (h - 1) / 2.0,
        jnp.arange(w, dtype=jnp.float32) - (w - 1) / 2.0,
        indexing="ij",
    )

    def one(image, s, off, a, z):
        c, si = jnp.cos(a), jnp.sin(a)
        # Input coordinates of every output pixel: the window's frame, then the image's.
        src_x = s * z * (c * xs - si * ys) + off[0] * w + (w - 1) / 2.0
        src_y = s * z * (si * xs + c * ys) + off[1] * h + (h - 1) / 2.0

        def channel(plane):
            return jax.scipy.ndimage.map_coordinates(plane, [src_y, src_x], order=1, mode="nearest")

        return jax.vmap(channel, in_axes=-1, out_axes=-1)(image)

    out = jax.vmap(one)(flat, scale, offset, angle, zoom)
    return _to_uint8(out).reshape(shape)


# =============================================================================
# Colour
# =============================================================================

# ITU-R BT.601 luma weights, as torchvision's and PIL's greyscale.
_LUMA = (0.299, 0.587, 0.114)


def color_jitter(images, rng, strength: float):
    """uint8 images [..., H, W, 3] with brightness, contrast and saturation each scaled by a
    factor uniform in [1 - strength, 1 + strength] per image (in that order, as torchvision's
    ColorJitter applies them by default); the hue is kept. Same shape and dtype out."""
    lead = images.shape[:-3]
    x = images.astype(jnp.float32)
    k_b, k_c, k_s = jax.random.split(rng, 3)

    def factor(key):
        f = jax.random.uniform(key, lead, minval=1.0 - strength, maxval=1.0 + strength)
        return f[..., None, None, None]

    luma = jnp.asarray(_LUMA, jnp.float32)
    x = jnp.clip(x * factor(k_b), 0.0, 255.0)
    grey_mean = jnp.mean(x @ luma, axis=(-2, -1))[..., None, None, None]
    x = jnp.clip(grey_mean + factor(k_c) * (x - grey_mean), 0.0, 255.0)
    grey = (x @ luma)[..., None]
    x = grey + factor(k_s) * (x - grey)
    return _to_uint8(x)


def _to_uint8(x):
    return jnp.round(jnp.clip(x, 0.0, 255.0)).astype(jnp.uint8)
