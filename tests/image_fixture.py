"""Images of other bit depths, for the tests of `slapjax.images` and of its users.

    png16(array_uint16)          # a 16-bit grayscale ([H, W]) or RGB ([H, W, 3]) PNG's bytes
    widened(array_uint8, seed)   # the same picture in 16 bits: v * 256 + a random low byte

PIL writes 16-bit grayscale PNGs but not 16-bit colour ones, so `png16` writes the file
itself (IHDR bit depth 16, big-endian samples, filter 0 on every row).
"""

from __future__ import annotations

import struct
import zlib

import numpy as np


def _chunk(kind: bytes, data: bytes) -> bytes:
    body = kind + data
    return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))


def png16(array: np.ndarray) -> bytes:
    """A 16-bit PNG of a uint16 [H, W] (grayscale) or [H, W, 3] (RGB) array."""
    assert array.dtype == np.uint16 and array.ndim in (2, 3)
    height, width = array.shape[:2]
    colour = 0 if array.ndim == 2 else 2
    rows = array.astype(">u2").reshape(height, -1)
    raw = b"".join(b"\x00" + row.tobytes() for row in rows)
    header = struct.pack(">IIBBBBB", width, height, 16, colour, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _chunk(b"IHDR", header)
        + _chunk(b"IDAT", zlib.compress(raw))
        + _chunk(b"IEND", b"")
    )


def widened(array: np.ndarray, seed: int = 0) -> np.ndarray:
    """An 8-bit image as 16 bits, v * 256 + noise in the low byte: its high byte is `array`."""
    low = np.random.default_rng(seed).integers(0, 256, array.shape)
    return (array.astype(np.uint16) << 8) | low.astype(np.uint16)
