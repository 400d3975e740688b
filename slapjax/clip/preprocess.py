"""CLIP image preprocessing, numerically the same as transformers' CLIP image processor.

The reference is transformers' PIL-backend `CLIPImageProcessorPil` (in transformers 5 the
default `CLIPImageProcessor` is the torchvision backend, whose antialiasing differs slightly
and which needs torchvision). Steps, in its order and dtypes:

1. convert to RGB;
2. resize with PIL bicubic so the shorter side is `image_size`; the longer side is
   `int(image_size * long / short)` (truncated, as torchvision's rule);
3. centre crop to `image_size` squared, top/left offset `(size - crop) // 2`; an image smaller
   than the crop is zero-padded around it first (only after resizing, so never for CLIP's
   own settings);
4. rescale by 1/255 in float64, then cast to float32;
5. normalise with CLIP's mean and std in float32.

The output is float32 NHWC, what `encode_image` takes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from PIL import Image

from slapjax import images as images_lib

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def _as_pil_list(images) -> list[Image.Image]:
    if isinstance(images, Image.Image):
        return [images]
    if isinstance(images, np.ndarray):
        if images.ndim == 3:
            images = images[None]
        if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
            raise ValueError(
                f"expected uint8 images (N, H, W, 3) or (H, W, 3), got {images.dtype} "
                f"{images.shape}"
            )
        return [Image.fromarray(image) for image in images]
    if isinstance(images, Sequence):
        # Images of different sizes arrive as a list.
        return [pil for image in images for pil in _as_pil_list(image)]
    raise TypeError(f"expected PIL images or uint8 arrays, got {type(images).__name__}")


def _resize_shorter(image: Image.Image, size: int) -> Image.Image:
    width, height = image.size
    short, long = min(width, height), max(width, height)
    new_long = int(size * long / short)
    new = (size, new_long) if width <= height else (new_long, size)
    if new == image.size:
        return image
    return image.resize(new, resample=Image.Resampling.BICUBIC)


def _center_crop(array: np.ndarray, size: int) -> np.ndarray:
    height, width = array.shape[:2]
    if height < size or width < size:
        padded = np.zeros((max(height, size), max(width, size), array.shape[2]), array.dtype)
        top, left = (
            math.ceil((padded.shape[0] - height) / 2),
            math.ceil((padded.shape[1] - width) / 2),
        )
        padded[top : top + height, left : left + width] = array
        array, (height, width) = padded, padded.shape[:2]
    top, left = (height - size) // 2, (width - size) // 2
    return array[top : top + size, left : left + size]


def preprocess_images(
    images,
    image_size: int = 224,
    *,
    mean: Sequence[float] = CLIP_MEAN,
    std: Sequence[float] = CLIP_STD,
) -> np.ndarray:
    """PIL image(s) or uint8 (N, H, W, 3) / (H, W, 3) arrays -> float32 (N, S, S, 3).

    A list may mix sizes. `image_size` is the model's (`config.vision.image_size`).
    """
    out = []
    for image in _as_pil_list(images):
        if image.mode != "RGB":  # 16-bit and float too, by the project's one rule
            image = Image.fromarray(images_lib.rgb8(image))
        array = np.asarray(_resize_shorter(image, image_size))
        array = _center_crop(array, image_size)
        array = (array.astype(np.float64) * (1 / 255)).astype(np.float32)
        out.append((array - np.asarray(mean, np.float32)) / np.asarray(std, np.float32))
    return np.stack(out)
