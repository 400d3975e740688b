"""What a request may hold, read and checked: the body, the image, the tasks, sigma_bound.

Two body forms, both for `/v1/predict` and `/v1/task-obstacle`:

    application/json      {"image": "<base64 of a JPEG or PNG>", "tasks": ["...", ...],
                           "sigma_bound": 2.0}                  (sigma_bound: obstacles only)
    multipart/form-data   an `image` file part, a `tasks` field holding a JSON list of
                          strings, and (obstacles only) a `sigma_bound` field

Every check raises `RequestError(status, message)`, the message naming the field and the
limit, which the app answers as `{"error": message}` with that status: 400 for a body or an
image that cannot be read, 413 for a body over the limit, 415 for another content type or
image format, 422 for values out of range. Nothing here imports torch, so the server can
answer these while the model is still loading.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import io
import json
import math

import numpy as np
from PIL import Image, UnidentifiedImageError
from starlette.requests import Request

IMAGE_FORMATS = ("JPEG", "PNG")
PREDICT_FIELDS = frozenset({"image", "tasks"})
OBSTACLE_FIELDS = frozenset({"image", "tasks", "sigma_bound"})


class RequestError(Exception):
    """A request the service refuses: `status` (4xx) and a message naming the problem.

    Also the 500 of a request whose region the model gave as NaN or infinity (app.py).
    """

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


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


@dataclasses.dataclass
class Query:
    """A request's content, still encoded: the image file's bytes and the checked fields."""

    image: bytes
    tasks: list[str]
    sigma_bound: float | None = None


# =============================================================================
# The body
# =============================================================================


async def read_body(request: Request, limit: int) -> bytes:
    """The whole body, refused with 413 as soon as it is known to exceed `limit` bytes."""
    declared = request.headers.get("content-length")
    if declared is not None:
        if not declared.isdigit():
            raise RequestError(400, f"content-length: not a number ({declared!r})")
        if int(declared) > limit:
            raise RequestError(413, f"body: {declared} bytes, at most {limit} are accepted")
    chunks, size = [], 0
    async for chunk in request.stream():  # also bounds a chunked body without a length
        size += len(chunk)
        if size > limit:
            raise RequestError(413, f"body: more than {limit} bytes, at most {limit} are accepted")
        chunks.append(chunk)
    return b"".join(chunks)


async def parse_query(request: Request, body: bytes, fields: frozenset[str]) -> Query:
    """The JSON or multipart body -> Query, every field checked but the image still encoded."""
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type == "application/json":
        values = _json_fields(body)
    elif content_type == "multipart/form-data":
        values = await _multipart_fields(request, body)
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


def _json_fields(body: bytes) -> dict:
    try:
        values = json.loads(body)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RequestError(400, f"body: not valid JSON ({e})") from None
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


async def _multipart_fields(request: Request, body: bytes) -> dict:
    async def replay():  # the body was read (and bounded) already; the form parser reads it again
        return {"type": "http.request", "body": body, "more_body": False}

    try:
        form = await Request(request.scope, replay).form(max_files=1, max_fields=8)
    except Exception as e:  # starlette raises its own types for a malformed multipart body
        raise RequestError(400, f"body: not a valid multipart form ({e})") from None
    values = {}
    for name, value in form.multi_items():
        if name in values:
            raise RequestError(422, f"{name}: given more than once")
        if name == "image":
            if isinstance(value, str):
                raise RequestError(422, "image: expected a file part, got a text field")
            values[name] = await value.read()
        elif name == "tasks":
            try:
                values[name] = json.loads(value if isinstance(value, str) else await value.read())
            except (UnicodeDecodeError, json.JSONDecodeError):
                raise RequestError(422, "tasks: expected a JSON list of strings") from None
        elif name == "sigma_bound":
            try:
                values[name] = float(value) if isinstance(value, str) else value
            except ValueError:
                raise RequestError(422, f"sigma_bound: not a number ({value!r})") from None
        else:
            values[name] = value
    await form.close()
    return values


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
    if not math.isfinite(value) or not 0 < value <= limits.max_sigma_bound:
        raise RequestError(
            422, f"sigma_bound: {value!r} is out of range (0, {limits.max_sigma_bound}]"
        )
    return float(value)


def decode_image(data: bytes, limits: Limits) -> np.ndarray:
    """A JPEG or PNG file -> uint8 RGB [H, W, 3], its size checked before it is decoded."""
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
            return np.asarray(image.convert("RGB"))
        except (OSError, ValueError, SyntaxError) as e:  # truncated or corrupted data
            raise RequestError(400, f"image: cannot decode it ({e})") from None
