"""Images of any mode and bit depth to the model's 8-bit RGB: the one rule, in one function.

    array = images.rgb8(pil_image)        # uint8 [H, W, 3], or UnsupportedImage
    array = images.rgb8(uint16_array)     # [H, W, 3] arrays too (video frames, rgb48)

Every place an image enters uses it: the service (`serving.inputs.decode_image`),
`python -m slapjax predict`, the torch predictor given a path or a PIL image, CLIP's
preprocessing of PIL images, and the data pipeline's video frames
(`data_pipeline.egoexo.frame_image`: prepare and the online stream). PIL's own
`convert("RGB")` is right for 8-bit modes but clips a 16-bit grayscale image (mode "I;16")
to white and a [0, 1] float one ("F") to black, so deeper images are scaled here:

* 8-bit modes ("1", "L", "LA", "P", "PA", "RGB", "RGBA", "RGBX", "CMYK", "YCbCr"): PIL's
  `convert("RGB")` (alpha is dropped, as before).
* 16-bit integers ("I;16", "I;16B", "I;16L", "I;16N" and uint16 arrays): the high byte,
  v >> 8. It is what PIL itself does when it reads a 16-bit RGB PNG (and libpng's
  `png_set_strip_16`), so a 16-bit grayscale and a 16-bit colour copy of one picture read
  alike; an 8-bit image widened the PNG way (v * 257) comes back exactly.
* Floats ("F" and float arrays): values in [0, 1], the convention of float TIFFs, scaled to
  round(v * 255). A float image with values outside [0, 1], or NaN, is refused: its range is
  unknown (HDR radiance, depth, ...), and any scaling would be a guess.
* Anything else ("I", 32-bit integers of unknown range; "LAB", which needs a colour-managed
  conversion; premultiplied "La"; signed 16-bit) is refused.

A refusal is `UnsupportedImage`, whose message names the mode and why; the service answers
it with 415 and the predict command with one line. Nothing here imports torch or JAX.
"""

from __future__ import annotations

import numpy as np
from PIL import Image

EIGHT_BIT_MODES = frozenset({"1", "L", "LA", "P", "PA", "RGB", "RGBA", "RGBX", "CMYK", "YCbCr"})
SIXTEEN_BIT_MODES = frozenset({"I;16", "I;16B", "I;16L", "I;16N"})
FLOAT_MODES = frozenset({"F"})
WHY_NOT = {
    "I": "32-bit integer pixels, whose range is unknown",
    "LAB": "CIELAB needs a colour-managed conversion",
    "La": "premultiplied alpha",
    "RGBa": "premultiplied alpha",
    "I;16S": "signed 16-bit pixels",
}


class UnsupportedImage(ValueError):
    """An image with no safe 8-bit RGB reading; `mode` is its PIL mode (or array dtype)."""

    def __init__(self, mode: str, why: str):
        super().__init__(
            f"mode {mode!r}: {why}; no safe 8-bit scaling (give an 8-bit or 16-bit image)"
        )
        self.mode = mode


def rgb8(image: Image.Image | np.ndarray) -> np.ndarray:
    """A PIL image of any mode, or an [H, W] / [H, W, 3] array, -> uint8 RGB [H, W, 3]."""
    if isinstance(image, np.ndarray):
        return _array_rgb8(image)
    mode = image.mode
    if mode in EIGHT_BIT_MODES:
        return np.asarray(image if mode == "RGB" else image.convert("RGB"))
    if mode in SIXTEEN_BIT_MODES or mode in FLOAT_MODES:
        return _array_rgb8(np.asarray(image), mode)
    raise UnsupportedImage(mode, WHY_NOT.get(mode, "not a mode this reader knows"))


def _array_rgb8(array: np.ndarray, mode: str | None = None) -> np.ndarray:
    mode = mode or str(array.dtype)
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3 or array.shape[-1] not in (1, 3):
        raise UnsupportedImage(mode, f"expected [H, W] or [H, W, 3] pixels, got {array.shape}")
    if array.dtype == np.uint8:
        out = array
    elif array.dtype.kind == "u" and array.dtype.itemsize == 2:  # any byte order
        out = (array.astype(np.uint16) >> 8).astype(np.uint8)
    elif array.dtype.kind == "f":
        finite = np.isfinite(array)
        if not finite.all():
            raise UnsupportedImage(mode, f"{int((~finite).sum())} pixel value(s) NaN or infinite")
        low, high = float(array.min()), float(array.max())
        if low < 0 or high > 1:
            raise UnsupportedImage(
                mode, f"float pixels from {low:.6g} to {high:.6g}, outside [0, 1]"
            )
        out = np.rint(array.astype(np.float64) * 255).astype(np.uint8)
    else:
        raise UnsupportedImage(mode, f"{array.dtype} pixels")
    if out.shape[-1] == 1:
        out = np.repeat(out, 3, axis=-1)
    return np.ascontiguousarray(out)
