"""`slapjax.images.rgb8`, the one rule by which every reader of the project turns an image of
any mode and bit depth into 8-bit RGB: 16-bit images read as their 8-bit copies, [0, 1]
floats are scaled, the modes with no safe reading are refused naming the mode, 8-bit modes
read as PIL reads them, and the data pipeline's video frames follow the same rule.
"""

import io

import av
import numpy as np
import pytest
from image_fixture import png16, widened
from PIL import Image

from data_pipeline import egoexo
from slapjax import images


def rgb(height=12, width=10, seed=0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def opened(data: bytes) -> Image.Image:
    return Image.open(io.BytesIO(data))


def saved(image: Image.Image, fmt: str) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format=fmt)
    return buffer.getvalue()


def test_a_16_bit_grayscale_png_reads_as_its_8_bit_copy():
    gray = rgb()[..., 0]
    expected = np.repeat(gray[..., None], 3, axis=-1)
    for sixteen in (gray.astype(np.uint16) * 257, widened(gray, seed=1)):  # PNG's way, noisy
        with opened(png16(sixteen)) as image:
            assert image.mode == "I;16"  # what PIL's convert("RGB") clips to white
            np.testing.assert_array_equal(images.rgb8(image), expected)
    # PIL writes I;16 itself too: the same.
    with opened(saved(Image.fromarray(gray.astype(np.uint16) * 257), "PNG")) as image:
        np.testing.assert_array_equal(images.rgb8(image), expected)


def test_a_16_bit_colour_png_and_uint16_arrays_read_as_the_8_bit_copy():
    colour = rgb(seed=2)
    sixteen = widened(colour, seed=3)
    with opened(png16(sixteen)) as image:
        np.testing.assert_array_equal(images.rgb8(image), colour)
    np.testing.assert_array_equal(images.rgb8(sixteen), colour)
    np.testing.assert_array_equal(images.rgb8(sixteen.astype(">u2")), colour)  # byte order
    # The grayscale and colour copies of one gray picture read alike.
    gray = np.repeat(colour[..., :1], 3, axis=-1)
    with opened(png16(widened(gray[..., 0], seed=4))) as a, opened(png16(widened(gray))) as b:
        np.testing.assert_array_equal(images.rgb8(a), images.rgb8(b))


def test_floats_in_0_1_are_scaled_and_others_refused(tmp_path):
    colour = rgb(seed=5)
    floats = colour.astype(np.float32) / 255
    np.testing.assert_array_equal(images.rgb8(floats), colour)
    Image.fromarray(floats[..., 1]).save(tmp_path / "f.tiff")  # mode F, one channel
    with Image.open(tmp_path / "f.tiff") as image:
        assert image.mode == "F"
        np.testing.assert_array_equal(images.rgb8(image)[..., 0], colour[..., 1])
    with pytest.raises(images.UnsupportedImage, match=r"^mode 'F': float pixels from 0 to 4, "
                       r"outside \[0, 1\]; no safe 8-bit scaling") as refused:  # fmt: skip
        images.rgb8(Image.fromarray(floats[..., 0] * 0 + np.linspace(0, 4, 10, dtype=np.float32)))
    assert refused.value.mode == "F"
    nan = floats.copy()
    nan[0, 0, 0] = np.nan
    with pytest.raises(images.UnsupportedImage, match=r"^mode 'float32': 1 pixel value\(s\) NaN"):
        images.rgb8(nan)


@pytest.mark.parametrize(
    "image, pattern",
    [
        (Image.new("I", (4, 4)), r"^mode 'I': 32-bit integer pixels, whose range is unknown"),
        (Image.new("LAB", (4, 4)), r"^mode 'LAB': CIELAB needs a colour-managed conversion"),
        (Image.new("La", (4, 4)), r"^mode 'La': premultiplied alpha"),
        (np.zeros((4, 4, 3), np.int32), r"^mode 'int32': int32 pixels"),
        (np.zeros((4, 4, 4), np.uint8), r"^mode 'uint8': expected \[H, W\] or \[H, W, 3\]"),
    ],
    ids=["I", "LAB", "La", "int32 array", "four channels"],
)
def test_modes_with_no_safe_reading_are_refused_naming_the_mode(image, pattern):
    with pytest.raises(images.UnsupportedImage, match=pattern):
        images.rgb8(image)


@pytest.mark.parametrize("mode", sorted(images.EIGHT_BIT_MODES))
def test_8_bit_modes_read_as_pil_reads_them(mode):
    source = Image.fromarray(rgb(seed=6))
    image = source.convert(mode) if mode != "P" else source.quantize(16)
    out = images.rgb8(image)
    assert out.dtype == np.uint8 and out.shape == (12, 10, 3)
    np.testing.assert_array_equal(out, np.asarray(image.convert("RGB")))


def write_video(path, frames: list[np.ndarray], pix_fmt: str, codec="png") -> None:
    """A lossless (PNG in MOV) video of uint8 (rgb24) or uint16 (rgb48le) frames."""
    with av.open(str(path), "w") as out:
        stream = out.add_stream(codec, rate=10)
        stream.height, stream.width = frames[0].shape[:2]
        stream.pix_fmt = pix_fmt
        source = "rgb48le" if frames[0].dtype == np.uint16 else "rgb24"
        for frame in frames:
            out.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format=source)))
        out.mux(stream.encode())


def test_video_frames_of_any_depth_follow_the_rule(tmp_path):
    frames = [rgb(24, 32, seed=10 + i) for i in range(3)]
    write_video(tmp_path / "eight.mov", frames, "rgb24")
    write_video(tmp_path / "sixteen.mov", [widened(f, seed=i) for i, f in enumerate(frames)],
                "rgb48be")  # fmt: skip
    for name in ("eight.mov", "sixteen.mov"):
        with egoexo.RgbVideo(tmp_path / name) as video:
            read = [egoexo.frame_image(frame) for _, frame in video.frames()]
        assert len(read) == len(frames)
        for image, frame in zip(read, frames, strict=True):
            assert image.mode == "RGB"
            # The high byte, as for a 16-bit PNG: exactly the 8-bit original. (FFmpeg's own
            # conversion to rgb24 rounds instead: half of these pixels one level up.)
            np.testing.assert_array_equal(np.asarray(image), frame, err_msg=name)
