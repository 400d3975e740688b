"""What a request may hold, read and checked: the body, the image, the tasks, sigma_bound.

Two body forms, both for `/v1/predict` and `/v1/task-obstacle`:

    application/json      {"image": "<base64 of a JPEG or PNG>", "tasks": ["...", ...],
                           "sigma_bound": 2.0}                  (sigma_bound: obstacles only)
    multipart/form-data   an `image` file part, a `tasks` field holding a JSON list of
                          strings, and (obstacles only) a `sigma_bound` field

Every check raises `RequestError(status, message)`, the message naming the field and the
limit, which the app answers as `{"error": message}` with that status: 400 for a body or an
image that cannot be read (not JSON, JSON nested deeper than `max_json_depth`, text that is
not valid Unicode: a lone surrogate such as "\\ud800" in JSON, bytes that are not UTF-8 in a
multipart field), 408 for a body that has not arrived within `body_timeout_s` (the
connection is then closed), 413 for a body over the limit, 415 for another content type,
image format or an image mode with no safe 8-bit reading (`slapjax.images`, the rule every
image reader of the project shares), 422 for values out of range. Nothing here imports
torch, so the server can answer these while the model is still loading.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import dataclasses
import io
import json
import math
import struct

import numpy as np
from PIL import Image, UnidentifiedImageError
from starlette.formparsers import MultiPartParser
from starlette.requests import Request

from slapjax import images

IMAGE_FORMATS = ("JPEG", "PNG")
# What PIL's decoders raise for damaged data (a truncated file, a bad chunk or Huffman table).
CORRUPT = (OSError, ValueError, SyntaxError, EOFError, IndexError, struct.error, ZeroDivisionError)
PREDICT_FIELDS = frozenset({"image", "tasks"})
OBSTACLE_FIELDS = frozenset({"image", "tasks", "sigma_bound"})


class RequestError(Exception):
    """A request the service refuses: `status` (4xx) and a message naming the problem.

    Also the 500 of a request whose region the model gave as NaN or infinity (app.py).
    """

    def __init__(self, status: int, message: str, close: bool = False):
        super().__init__(message)
        self.status = status
        self.message = message
        self.close = close  # answer with "connection: close" (the body was not read to its end)


@dataclasses.dataclass(frozen=True)
class Limits:
    """What one request may send; each is a command-line flag of `python -m ...serve`."""

    max_body_bytes: int = 16 << 20  # a 12 MB JPEG, base64-encoded
    min_image_side: int = 16  # pixels, the shorter side
    max_image_side: int = 8192  # pixels, the longer side
    max_image_pixels: int = 4096 * 4096  # width x height, read from the header before decoding
    max_tasks: int = 64
    max_task_chars: int = 512
    max_sigma_bound: float = 10.0
    max_json_depth: int = 16  # nested lists/objects in a JSON body or field (a good one: 2)
    body_timeout_s: float = 30.0  # the whole body, from the end of the request's head


@dataclasses.dataclass
class Query:
    """A request's content, still encoded: the image file's bytes and the checked fields."""

    image: bytes
    tasks: list[str]
    sigma_bound: float | None = None


# =============================================================================
# The body
# =============================================================================


async def read_body(request: Request, limits: Limits) -> bytes:
    """The whole body, refused with 413 as soon as it is known to exceed `max_body_bytes`.

    It must arrive within `body_timeout_s`, or it is a 408 (and the connection is closed: a
    slow client cannot hold it). A client that hangs up mid-body raises starlette's
    `ClientDisconnect`, which the app and the metrics count as a disconnect, not an error.
    """
    limit = limits.max_body_bytes
    declared = request.headers.get("content-length")
    if declared is not None:
        if not declared.isdigit():
            raise RequestError(400, f"content-length: not a number ({declared!r})")
        if int(declared) > limit:
            raise RequestError(413, f"body: {declared} bytes, at most {limit} are accepted")
    chunks, size = [], 0
    try:
        async with asyncio.timeout(limits.body_timeout_s):
            async for chunk in request.stream():  # also bounds a chunked body without a length
                size += len(chunk)
                if size > limit:
                    raise RequestError(
                        413, f"body: more than {limit} bytes, at most {limit} are accepted"
                    )
                chunks.append(chunk)
    except TimeoutError:
        of = f" of {declared}" if declared is not None else ""
        raise RequestError(
            408,
            f"body: not received within {limits.body_timeout_s:g} s ({size}{of} bytes came); "
            "the connection is closed",
            close=True,
        ) from None
    return b"".join(chunks)


async def parse_query(
    request: Request, body: bytes, fields: frozenset[str], limits: Limits | None = None
) -> Query:
    """The JSON or multipart body -> Query, every field checked but the image still encoded."""
    limits = limits or Limits()
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type == "application/json":
        values = _json_fields(body, limits.max_json_depth)
    elif content_type == "multipart/form-data":
        values = await _multipart_fields(request, body, limits.max_json_depth)
    else:
        raise RequestError(
            415,
            f"content-type {content_type or 'missing'!r}: send application/json or "
            "multipart/form-data",
        )
    unknown = sorted(set(values) - fields)
    if unknown:
        raise RequestError(
            422, f"unknown field {unknown[0]!r} (expected: {', '.join(sorted(fields))})"
        )
    for name in ("image", "tasks"):
        if name not in values:
            raise RequestError(422, f"{name}: missing")
    return Query(
        image=values["image"], tasks=values["tasks"], sigma_bound=values.get("sigma_bound")
    )


def load_json(data: bytes | str, what: str, max_depth: int, expected: str | None = None):
    """json.loads, refusing (400, naming `what`) what is not JSON or nests past `max_depth`.

    With `expected` (a multipart field's value), what is not JSON is a 422 "expected ...":
    the field's value is wrong, not the body.

    Deep nesting is refused rather than parsed: past ~1000 levels the parser itself raises
    RecursionError, and below that a deep value is never a valid request anyway. (ValueError
    also covers an integer literal past Python's 4300-digit limit.)
    """
    try:
        value = json.loads(data)
    except RecursionError:
        raise RequestError(400, f"{what}: JSON nested deeper than {max_depth} levels") from None
    except (UnicodeDecodeError, ValueError) as e:  # JSONDecodeError is a ValueError
        if expected:
            raise RequestError(422, f"{what}: expected {expected}") from None
        raise RequestError(400, f"{what}: not valid JSON ({e})") from None
    if json_depth(value) > max_depth:
        raise RequestError(400, f"{what}: JSON nested deeper than {max_depth} levels")
    return value


def json_depth(value) -> int:
    """How deeply lists and objects nest in a parsed JSON value (a scalar: 0), level by level."""
    depth, level = 0, [value]
    while containers := [c for c in level if isinstance(c, (list, dict))]:
        depth += 1
        level = [v for c in containers for v in (c.values() if isinstance(c, dict) else c)]
    return depth


def _json_fields(body: bytes, max_depth: int) -> dict:
    values = load_json(body, "body", max_depth)
    if not isinstance(values, dict):
        raise RequestError(400, f"body: expected a JSON object, got {type(values).__name__}")
    if "image" in values:
        image = values["image"]
        if not isinstance(image, str):
            raise RequestError(422, "image: expected a base64 string of a JPEG or PNG file")
        if image.startswith("data:") and "," in image:  # a data URL: data:image/png;base64,...
            image = image.split(",", 1)[1]
        try:
            values["image"] = base64.b64decode(image, validate=True)
        except (binascii.Error, ValueError):
            raise RequestError(400, "image: not valid base64") from None
    return values


class _RawFieldParser(MultiPartParser):
    """starlette's multipart parser, but a text field is kept as its bytes.

    starlette decodes a text field as UTF-8 and, where that fails, silently as Latin-1; the
    service decodes it itself, strictly, so bytes that are not UTF-8 are refused as they are
    in a JSON body. (It overrides one callback of starlette's parser and reads its current
    part; tests/test_serve.py's multipart cases would notice a change there.)
    """

    def on_part_end(self) -> None:
        part = self._current_part
        if part.file is None:
            self.items.append((part.field_name, bytes(part.data)))
        else:
            super().on_part_end()


async def _multipart_fields(request: Request, body: bytes, max_depth: int) -> dict:
    async def replay():  # the body was read (and bounded) already; the parser reads it again
        yield body

    parser = _RawFieldParser(request.headers, replay(), max_files=1, max_fields=8)
    try:
        form = await parser.parse()
    except Exception as e:  # starlette raises its own types for a malformed multipart body
        raise RequestError(400, f"body: not a valid multipart form ({e})") from None
    values = {}
    try:
        for name, value in form.multi_items():
            if name in values:
                raise RequestError(422, f"{name}: given more than once")
            if name == "image":
                if isinstance(value, bytes):
                    raise RequestError(422, "image: expected a file part, got a text field")
                values[name] = await value.read()
            elif name == "tasks":
                text = await _utf8(name, value)
                values[name] = load_json(text, name, max_depth, "a JSON list of strings")
            elif name == "sigma_bound":
                text = await _utf8(name, value)
                try:
                    values[name] = float(text)
                except ValueError:
                    raise RequestError(422, f"sigma_bound: not a number ({text!r})") from None
            else:
                values[name] = value
    finally:
        await form.close()
    return values


async def _utf8(name: str, value) -> str:
    """A multipart field's text (a text field, or a file part's content), decoded strictly."""
    data = value if isinstance(value, bytes) else await value.read()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise RequestError(400, f"{name}: not valid UTF-8 text ({e})") from None


# =============================================================================
# The fields
# =============================================================================


def check_tasks(tasks, limits: Limits) -> list[str]:
    """A non-empty list of at most `max_tasks` strings, each non-blank and not too long."""
    if not isinstance(tasks, list) or not all(isinstance(t, str) for t in tasks):
        raise RequestError(422, "tasks: expected a list of strings")
    if not tasks:
        raise RequestError(422, "tasks: empty; give at least one task")
    if len(tasks) > limits.max_tasks:
        raise RequestError(422, f"tasks: {len(tasks)} given, at most {limits.max_tasks}")
    for i, task in enumerate(tasks):
        try:  # JSON's \\u escapes can spell a lone surrogate, which is no text at all
            task.encode("utf-8")
        except UnicodeEncodeError as e:
            raise RequestError(
                400,
                f"tasks[{i}]: not valid Unicode text ({task[e.start]!r} at character {e.start}: "
                f"{e.reason})",
            ) from None
        if not task.strip():
            raise RequestError(422, f"tasks[{i}]: empty")
        if len(task) > limits.max_task_chars:
            raise RequestError(
                422, f"tasks[{i}]: {len(task)} characters, at most {limits.max_task_chars}"
            )
    return tasks


def check_sigma_bound(value, limits: Limits, default: float) -> float:
    """A finite number in (0, max_sigma_bound]; `default` when the request leaves it out."""
    if value is None:
        return default
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RequestError(422, f"sigma_bound: expected a number, got {value!r}")
    if isinstance(value, int) and abs(value) > 1 << 53:  # float() of a huge int overflows
        value = math.inf if value > 0 else -math.inf
    if not math.isfinite(value) or not 0 < value <= limits.max_sigma_bound:
        raise RequestError(
            422, f"sigma_bound: {value!r} is out of range (0, {limits.max_sigma_bound}]"
        )
    return float(value)


def decode_image(data: bytes, limits: Limits) -> np.ndarray:
    """A JPEG or PNG file -> uint8 RGB [H, W, 3], its size checked before it is decoded.

    Its pixels are read by `slapjax.images.rgb8`, the project's one rule for modes and bit
    depths (a 16-bit PNG is scaled, not clipped); a mode it refuses is a 415 naming the mode.
    """
    if not data:
        raise RequestError(422, "image: empty")
    try:
        image = Image.open(io.BytesIO(data))
    except UnidentifiedImageError:
        raise RequestError(400, "image: cannot decode it (not a JPEG or PNG file)") from None
    except Image.DecompressionBombError as e:
        raise RequestError(422, f"image: too large ({e})") from None
    with image:
        if image.format not in IMAGE_FORMATS:
            raise RequestError(415, f"image: {image.format} file; send a JPEG or PNG")
        width, height = image.size
        if min(width, height) < limits.min_image_side:
            raise RequestError(
                422,
                f"image: {width}x{height} is too small; the shorter side must be at least "
                f"{limits.min_image_side} pixels",
            )
        if max(width, height) > limits.max_image_side or width * height > limits.max_image_pixels:
            raise RequestError(
                422,
                f"image: {width}x{height} is too large; at most {limits.max_image_side} pixels "
                f"a side and {limits.max_image_pixels} in all",
            )
        try:
            # As `python -m slapjax predict` reads a file (no EXIF rotation).
            return images.rgb8(image)
        except images.UnsupportedImage as e:
            raise RequestError(415, f"image: {e}") from None
        except CORRUPT as e:  # truncated or corrupted data, as PIL's decoders report it
            raise RequestError(400, f"image: cannot decode it ({type(e).__name__}: {e})") from None
