"""The reference service over HTTP: answers equal the predictor's, batching changes nothing,
every bad request gets its 4xx and the server goes on, /healthz waits for the warm-up,
SIGTERM during a burst loses no accepted request, and JAX is never imported.

The server tests run for both backends (`server` is parametrised): `--backend torch` on the
smoke run's export and `--backend onnxruntime` on its `--format both` export (conftest's
`smoke_onnx`), whose answers equal the torch predictor's within 1e-4 and which imports
neither torch nor transformers.

The server runs as `python -m slapjax.export.serve` would, in a subprocess on a free
127.0.0.1 port, behind a prelude that refuses (and reports) any import of JAX.
"""

import asyncio
import base64
import collections
import concurrent.futures
import contextlib
import io
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time

import httpx
import numpy as np
import pytest
from image_fixture import png16, widened
from PIL import Image
from safetensors.torch import load_file, save_file
from starlette.testclient import TestClient

from slapjax import obstacles
from slapjax.export import serve, writer
from slapjax.export import torch_predictor as tp
from slapjax.export.serving import answers, inputs
from slapjax.export.serving.app import Options, Service, create_app
from slapjax.export.serving.batcher import Batcher, Overloaded, TextCache
from slapjax.export.serving.inputs import RequestError
from slapjax.export.serving.metrics import Metrics

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# An answer computed alone is the predictor's, bit for bit (held to 1e-6 m). In a batch the
# same float32 rows go through GEMMs of other shapes, which MKL rounds differently (measured
# up to 1.1e-6 m on this model, ~25 ulp after the head's LayerNorms): held to 1e-5 m.
ALONE, BATCHED = 1e-6, 1e-5
# onnxruntime's answers against the torch predictor's: two float32 programs (the issue: 1e-4).
ONNX_VS_TORCH = 1e-4
TASKS = ["turn on the stove", "Wash   the DISHES!!", "café’s knife &amp; fork", "open fridge"]
# Small limits, so each is cheap to cross.
LIMITS = ["--max-body-bytes", "300000", "--max-tasks", "8", "--max-task-chars", "100",
          "--min-image-side", "16", "--max-image-side", "1024",
          "--max-sigma-bound", "5"]  # fmt: skip

NO_JAX = """
import atexit, sys
BANNED = ("jax", "jaxlib", "flax", "optax", "orbax")
if "onnxruntime" in sys.argv:  # --backend onnxruntime: no torch either
    BANNED += ("torch", "transformers")
class NoJax:  # every import of JAX is reported, then refused
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BANNED:
            print(f"JAX IMPORT ATTEMPTED: {name}", file=sys.stderr, flush=True)
            raise ImportError(f"{name}: the service must not import JAX")
sys.meta_path.insert(0, NoJax())
atexit.register(lambda: print("JAX MODULES AT EXIT:",
    sorted(m for m in sys.modules if m.split(".")[0] in BANNED), file=sys.stderr, flush=True))
from slapjax.export.serve import main
sys.exit(main(sys.argv[1:]))
"""


# =============================================================================
# Fixtures: a one-step smoke run's export, the predictor, the server
# =============================================================================


@pytest.fixture(scope="module")
def export(smoke_run):
    """The session's one-step smoke run's export (tests/conftest.py): copy it to change it."""
    return smoke_run["export"]


@pytest.fixture(scope="module")
def predictor(export):
    return tp.SlapPredictor.from_export(export)


class ServerProcess:
    """The service in a subprocess (JAX refused); `early` holds what it said before ready."""

    def __init__(self, export, log_path, *flags):
        self.log_path = log_path
        self.log = open(log_path, "w")
        command = [sys.executable, "-c", NO_JAX, "--export", str(export), "--port", "0", *flags]
        self.process = subprocess.Popen(
            command, cwd=REPO, stdout=self.log, stderr=subprocess.STDOUT
        )
        self.early = []  # (route, status, body) answered while loading
        self.url = self.wait_for(r"serving on (http://\S+)").group(1)
        self.http = httpx.Client(base_url=self.url, timeout=60)

    def wait_for(self, pattern, timeout=240):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            found = re.search(pattern, self.text())
            if found:
                return found
            if self.process.poll() is not None:
                raise AssertionError(f"the server exited: {self.text()[-3000:]}")
            time.sleep(0.02)
        raise AssertionError(f"no {pattern!r} in the log after {timeout} s: {self.text()[-3000:]}")

    def wait_ready(self, timeout=240):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            health = self.http.get("/healthz")
            if health.status_code == 200:
                return health.json()
            self.early.append(("/healthz", health.status_code, health.json()))
            if len(self.early) == 1:  # and a prediction, while loading
                reply = post_json(self.http, image_b64(png(40, 40)), ["wash the dishes"])
                self.early.append(("/v1/predict", reply.status_code, reply.json()))
            time.sleep(0.02)
        raise AssertionError(f"not ready after {timeout} s: {self.text()[-3000:]}")

    def text(self):
        return self.log_path.read_text()

    def stop(self, timeout=60):
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.wait(timeout=timeout)
        finally:
            if self.process.poll() is None:
                self.process.kill()
            self.log.close()
            self.http.close()


@pytest.fixture(scope="module", params=["torch", "onnxruntime"])
def server(request, export, tmp_path_factory):
    backend = request.param
    folder = export if backend == "torch" else request.getfixturevalue("smoke_onnx")
    # A long --max-wait-ms so that concurrent requests surely meet in one batch.
    log_path = tmp_path_factory.mktemp("server") / "serve.log"
    flags = ["--max-batch", "32", "--max-wait-ms", "200", "--backend", backend, *LIMITS]
    proc = ServerProcess(folder, log_path, *flags)
    proc.backend = backend
    # Its answers against the torch predictor's: the same program, or onnxruntime's.
    proc.atol = ALONE if backend == "torch" else ONNX_VS_TORCH
    proc.ready = proc.wait_ready()
    yield proc
    proc.stop()


# =============================================================================
# Requests
# =============================================================================


def image_array(height, width, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def encode(array, fmt="PNG", **kwargs) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format=fmt, **kwargs)
    return buffer.getvalue()


def png(height, width, seed=0) -> bytes:
    return encode(image_array(height, width, seed))


def image_b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def post_json(client, image, tasks, route="/v1/predict", **extra):
    return client.post(route, json={"image": image, "tasks": tasks, **extra})


def decoded(data: bytes) -> np.ndarray:
    with Image.open(io.BytesIO(data)) as image:
        return np.asarray(image.convert("RGB"))


def regions_array(reply):
    regions = reply["regions"]
    return np.array([r["mean"] for r in regions]), np.array([r["sigma"] for r in regions])


def metric(server, pattern) -> float:
    """Sum of the /metrics samples whose line matches `pattern` (0 if none)."""
    text = server.http.get("/metrics").text
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
               if not line.startswith("#") and re.match(pattern, line))  # fmt: skip


def served_predictions(server) -> float:
    """Prediction requests answered (whatever the status; not those whose client hung up)."""
    return metric(server, r'slap_requests_total\{endpoint="/v1/(predict|task-obstacle)",status="\d')


# =============================================================================
# Health and answers
# =============================================================================


def test_healthz_is_not_ready_before_the_warm_up(server):
    assert server.early, "the server was ready at its first answer; nothing checked the loading"
    route, status, body = server.early[0]
    assert (route, status, body) == ("/healthz", 503, {"status": "loading"})
    predict = [e for e in server.early if e[0] == "/v1/predict"]
    assert predict and predict[0][1] == 503 and "still loading" in predict[0][2]["error"]
    assert all(e[1] == 503 for e in server.early)
    # Ready means loaded and warmed up; the log says so in that order.
    assert server.ready["status"] == "ready" and server.ready["warmup_seconds"] > 0
    assert server.ready["image_size"] == 32 and server.ready["modes"] == 1
    assert server.ready["backend"] == server.backend
    backend = f'slap_backend_info{{backend="{server.backend}",device="cpu"}}'
    assert metric(server, re.escape(backend)) == 1
    log = server.text()
    assert log.index("serving on") < log.index("warm-up")


def test_predict_equals_the_predictor(server, predictor):
    cases = [
        (png(40, 48, seed=1), TASKS),  # not square: resized and cropped as the predictor does
        (png(32, 32, seed=2), ["turn on the stove"]),
        (encode(image_array(70, 50, seed=3), "JPEG", quality=90), TASKS[::-1] + TASKS[:1]),
    ]
    for data, tasks in cases:
        mean, sigma = predictor.predict(decoded(data), tasks)
        for reply in (
            post_json(server.http, image_b64(data), tasks),
            server.http.post(
                "/v1/predict",
                files={"image": ("k.png", data)},
                data={"tasks": json.dumps(tasks)},
                timeout=60,
            ),  # fmt: skip
        ):
            assert reply.status_code == 200, reply.text
            body = reply.json()
            assert body["frame"] == answers.FRAME and "x forward, y left, z up" in body["frame"]
            assert [r["task"] for r in body["regions"]] == tasks
            assert all("modes" not in r for r in body["regions"])  # a one-mode export
            got_mean, got_sigma = regions_array(body)
            np.testing.assert_allclose(got_mean, mean[0].numpy(), rtol=0, atol=server.atol)
            np.testing.assert_allclose(got_sigma, sigma[0].numpy(), rtol=0, atol=server.atol)
            if server.backend == "torch":  # in fact, bit for bit
                np.testing.assert_array_equal(got_mean, mean[0].numpy())


def test_task_obstacle_is_algorithm_1(server, predictor):
    data, tasks = png(48, 48, seed=4), TASKS[:3]
    mean, sigma = predictor.predict(decoded(data), tasks)
    for bound, extra in ((1.5, {"sigma_bound": 1.5}), (obstacles.SIGMA_BOUND, {})):
        reply = post_json(server.http, image_b64(data), tasks, "/v1/task-obstacle", **extra)
        assert reply.status_code == 200, reply.text
        body = reply.json()
        expected = obstacles.task_obstacle(mean[0].numpy(), sigma[0].numpy(), sigma_bound=bound)
        assert body["sigma_bound"] == bound and body["frame"] == answers.FRAME
        polygon = np.array(body["polygon"])
        np.testing.assert_allclose(polygon, expected.hull, rtol=0, atol=server.atol)
        # The area moves by about the hull's perimeter (a few metres) times the error.
        assert body["area"] == pytest.approx(expected.area, abs=1e-6 + 10 * server.atol)
        assert [r["task"] for r in body["regions"]] == tasks
    form = dict(data={"tasks": json.dumps(tasks), "sigma_bound": "1.5"}, timeout=60)
    reply = server.http.post("/v1/task-obstacle", files={"image": ("k.png", data)}, **form)
    assert reply.status_code == 200 and reply.json()["sigma_bound"] == 1.5


def test_batched_answers_equal_unbatched_ones(server):
    requests = [(image_b64(png(32 + i, 32, seed=10 + i)), TASKS[: 1 + i % 4] + [f"task {i}"])
                for i in range(24)]  # fmt: skip
    count, images = (
        metric(server, "slap_batch_size_count"),
        metric(server, "slap_batch_size_sum"),
    )
    alone = [post_json(server.http, *r).json() for r in requests]  # one at a time: batches of 1
    assert metric(server, "slap_batch_size_sum") - images == len(requests)
    assert metric(server, "slap_batch_size_count") - count == len(requests)

    barrier = threading.Barrier(len(requests))

    def together(r):
        with httpx.Client(base_url=server.url, timeout=60) as client:
            barrier.wait()
            return post_json(client, *r).json()

    count, images = (
        metric(server, "slap_batch_size_count"),
        metric(server, "slap_batch_size_sum"),
    )
    with concurrent.futures.ThreadPoolExecutor(len(requests)) as pool:
        batched = list(pool.map(together, requests))
    batches = metric(server, "slap_batch_size_count") - count
    assert metric(server, "slap_batch_size_sum") - images == len(requests)
    assert batches < len(requests), "no two requests shared a forward pass"
    for a, b in zip(alone, batched, strict=True):
        assert [r["task"] for r in a["regions"]] == [r["task"] for r in b["regions"]]
        for x, y in zip(regions_array(a), regions_array(b), strict=True):
            np.testing.assert_allclose(x, y, rtol=0, atol=BATCHED)


# =============================================================================
# Bad requests
# =============================================================================


class Chunks:
    """A body sent in chunks (no content-length); iterable again, since every backend's server
    is sent the same request (a generator would be spent after the first)."""

    def __init__(self, size):
        self.size = size

    def __iter__(self):
        for _ in range(self.size // 65536 + 1):
            yield b"x" * 65536


def chunks(size):
    return Chunks(size)


JSON = {"content-type": "application/json"}
GOOD_IMAGE = image_b64(png(32, 32, seed=7))


def bad(what, status, pattern, **request):
    return pytest.param(request, status, pattern, id=what)


def bad_json(what, status, pattern, **body):
    return bad(what, status, pattern, json={"image": GOOD_IMAGE, "tasks": ["a"], **body})


def raw_json(tasks: str, extra: str = "") -> dict:
    """A body whose `tasks` (and `extra` fields) are JSON text, which Python values cannot
    always spell (a lone surrogate, deep nesting, a 5000-digit number)."""
    text = f'{{"image": "{GOOD_IMAGE}", "tasks": {tasks}{extra}}}'
    return dict(content=text.encode(), headers=JSON)


def nested(depth: int) -> str:
    return "[" * depth + "]" * depth


NOT_UTF8 = '["caf\xe9"]'.encode("latin-1")  # "café" in Latin-1: not UTF-8


BAD = [
    bad("body too large", 413, r"^body: 400002 bytes, at most 300000",
        content=b"{" + b" " * 400000 + b"}", headers=JSON),
    bad("chunked body too large", 413, r"^body: more than 300000 bytes",
        content=chunks(400000), headers=JSON),
    bad("not JSON", 400, r"^body: not valid JSON", content=b"{image", headers=JSON),
    bad("a JSON list", 400, r"^body: expected a JSON object, got list", json=[1, 2]),
    bad("another content type", 415, r"^content-type 'text/plain': send application/json",
        content=b"hi", headers={"content-type": "text/plain"}),
    bad("no image", 422, r"^image: missing$", json={"tasks": ["a"]}),
    bad("no tasks", 422, r"^tasks: missing$", json={"image": GOOD_IMAGE}),
    bad_json("unknown field", 422, r"^unknown field 'imgae'", imgae=1),
    bad_json("sigma_bound to predict", 422, r"^unknown field 'sigma_bound'", sigma_bound=1),
    bad_json("image not base64", 400, r"^image: not valid base64$", image="not base64!"),
    bad_json("image a number", 422, r"^image: expected a base64 string", image=3),
    bad_json("image empty", 422, r"^image: empty$", image=""),
    bad_json("image not an image", 400, r"^image: cannot decode it \(not a JPEG or PNG",
             image=image_b64(b"hello" * 50)),
    bad_json("image truncated", 400, r"^image: cannot decode it",
             image=image_b64(png(64, 64)[:300])),
    bad_json("image a GIF", 415, r"^image: GIF file; send a JPEG or PNG$",
             image=image_b64(encode(image_array(32, 32), "GIF"))),
    bad_json("image too small", 422, r"^image: 40x8 is too small; the shorter side must be at "
             r"least 16 pixels$", image=image_b64(png(8, 40))),
    bad_json("image too large", 422, r"^image: 1100x20 is too large; at most 1024 pixels a side",
             image=image_b64(png(20, 1100))),
    bad_json("no tasks given", 422, r"^tasks: empty; give at least one task$", tasks=[]),
    bad_json("tasks a string", 422, r"^tasks: expected a list of strings$", tasks="wash"),
    bad_json("tasks not strings", 422, r"^tasks: expected a list of strings$", tasks=["a", 1]),
    bad_json("too many tasks", 422, r"^tasks: 9 given, at most 8$", tasks=["a"] * 9),
    bad_json("task too long", 422, r"^tasks\[1\]: 101 characters, at most 100$",
             tasks=["a", "b" * 101]),
    bad_json("blank task", 422, r"^tasks\[1\]: empty$", tasks=["a", "  "]),
    bad_json("a task blank once cleaned", 422,
             r"^tasks\[1\]: empty or only whitespace \('&nbsp;'\); a task must be some text$",
             tasks=["a", "&nbsp;"]),
    bad("multipart, an unknown part", 422, r"^unknown field 'other'",
        data={"tasks": '["a"]'}, files={"other": ("x", b"1")}),
    bad("multipart, tasks not JSON", 422, r"^tasks: expected a JSON list of strings$",
        data={"tasks": "wash"}, files={"image": ("k.png", png(32, 32))}),
    bad("multipart, image as text", 422, r"^image: expected a file part",
        data={"tasks": '["a"]', "image": "abc"}, files={"tasks2": ("x", b"")}),
    bad("multipart, not a form", 400, r"^body: not a valid multipart form",
        content=b"garbage", headers={"content-type": "multipart/form-data; boundary=x"}),
    # Issue 27: each of these was a 500.
    bad("task a lone surrogate", 400,
        r"^tasks\[1\]: not valid Unicode text \('\\ud800' at character 2: surrogates",
        **raw_json('["a", "ab\\ud800"]')),
    bad("task a lone low surrogate", 400, r"^tasks\[0\]: not valid Unicode text",
        **raw_json('["\\udc80 wash"]')),
    bad("JSON nested 17 deep", 400, r"^body: JSON nested deeper than 16 levels$",
        **raw_json(nested(16))),
    bad("JSON nested 100000 deep", 400, r"^body: JSON nested deeper than 16 levels$",
        **raw_json(nested(100000))),
    bad("a 5000-digit number", 400, r"^body: not valid JSON \(Exceeds the limit",
        **raw_json('["a"]', ', "n": ' + "9" * 5000)),
    bad("multipart, tasks not UTF-8", 400, r"^tasks: not valid UTF-8 text \(.*byte 0xe9",
        data={"tasks": NOT_UTF8}, files={"image": ("k.png", png(32, 32))}),
    bad("multipart, tasks nested", 400, r"^tasks: JSON nested deeper than 16 levels$",
        data={"tasks": "[" * 40 + "]" * 40}, files={"image": ("k.png", png(32, 32))}),
]  # fmt: skip


@pytest.mark.parametrize("request_kwargs, status, pattern", BAD)
def test_every_bad_request_gets_its_4xx_and_the_server_goes_on(
    server, request_kwargs, status, pattern
):
    reply = server.http.post("/v1/predict", timeout=60, **request_kwargs)
    assert reply.status_code == status, reply.text
    assert re.search(pattern, reply.json()["error"]), reply.json()
    assert post_json(server.http, GOOD_IMAGE, ["wash the dishes"]).status_code == 200


@pytest.mark.parametrize(
    "value",
    [-1, 0, 5.5, "2", True, float("nan"), float("inf"), pytest.param(10**400, id="10**400")],
)
def test_a_bad_sigma_bound_gets_a_422(server, value):
    body = json.dumps({"image": GOOD_IMAGE, "tasks": ["a"], "sigma_bound": value})
    reply = server.http.post("/v1/task-obstacle", content=body, headers=JSON, timeout=60)
    assert reply.status_code == 422, reply.text
    assert reply.json()["error"].startswith("sigma_bound: "), reply.json()
    good = post_json(server.http, GOOD_IMAGE, ["a"], "/v1/task-obstacle", sigma_bound=5)
    assert good.status_code == 200


def test_other_routes_and_methods_answer_in_json(server):
    counted = r'slap_requests_total\{endpoint="/v1/predict",status="422"\}'
    before = metric(server, counted)
    assert post_json(server.http, GOOD_IMAGE, ["&nbsp;"]).status_code == 422
    form = dict(
        files={"image": ("k.png", png(32, 32))}, data={"tasks": '["a"]', "sigma_bound": "x"}
    )
    reply = server.http.post("/v1/task-obstacle", timeout=60, **form)
    assert reply.status_code == 422 and reply.json()["error"].startswith("sigma_bound: not a")
    assert server.http.get("/v1/predict").status_code == 405
    assert server.http.get("/nowhere").json() == {"error": "Not Found"}
    assert server.http.get("/healthz").status_code == 200
    assert metric(server, counted) == before + 1  # the 422 above, counted under its status


def test_a_16_bit_png_is_answered_as_its_8_bit_copy(server, predictor):
    colour = image_array(40, 48, seed=50)
    gray = colour[..., 0]
    copies = {  # each is `colour` or `gray` once read by the rule (tests/test_images.py)
        "16-bit gray, v * 257": (png16(gray.astype(np.uint16) * 257), gray),
        "16-bit gray, noisy low byte": (png16(widened(gray, seed=1)), gray),
        "16-bit colour": (png16(widened(colour, seed=2)), colour),
    }
    for name, (data, eight) in copies.items():
        expected = regions_array(post_json(server.http, image_b64(encode(eight)), TASKS).json())
        for reply in (
            post_json(server.http, image_b64(data), TASKS),
            server.http.post("/v1/predict", files={"image": ("k.png", data)},
                             data={"tasks": json.dumps(TASKS)}),
        ):  # fmt: skip
            assert reply.status_code == 200, (name, reply.text)
            for got, want in zip(regions_array(reply.json()), expected, strict=True):
                np.testing.assert_allclose(got, want, rtol=0, atol=1e-3, err_msg=name)
    # And not the all-white image's answer, which is what clipping gave.
    white = image_b64(encode(np.full((40, 48, 3), 255, np.uint8)))
    white = regions_array(post_json(server.http, white, TASKS).json())
    assert np.abs(white[0] - expected[0]).max() > 1e-3


def test_an_image_mode_with_no_safe_reading_is_a_415_naming_it(monkeypatch, tmp_path):
    # No JPEG or PNG decodes to such a mode; a float TIFF does, if the service took TIFFs.
    monkeypatch.setattr(inputs, "IMAGE_FORMATS", ("JPEG", "PNG", "TIFF"))
    Image.fromarray(np.linspace(0, 3, 32 * 32, dtype=np.float32).reshape(32, 32)).save(
        tmp_path / "f.tiff"
    )
    with pytest.raises(RequestError, match=r"^image: mode 'F': float pixels from 0 to 3, "
                       r"outside \[0, 1\]; no safe 8-bit scaling") as refused:  # fmt: skip
        inputs.decode_image((tmp_path / "f.tiff").read_bytes(), inputs.Limits())
    assert refused.value.status == 415


def raw_request(server, body_part: bytes, length: int, path="/v1/predict") -> socket.socket:
    """A connection that sent a request's head (content-length `length`) and `body_part`."""
    host, port = server.url.removeprefix("http://").split(":")
    conn = socket.create_connection((host, int(port)), timeout=60)
    head = f"POST {path} HTTP/1.1\r\nhost: {host}\r\ncontent-type: application/json\r\n"
    conn.sendall(f"{head}content-length: {length}\r\n\r\n".encode() + body_part)
    return conn


def test_a_client_gone_mid_body_is_one_line_and_no_500(server):
    pattern = r'slap_requests_total\{endpoint="/v1/predict",status="%s"\}'
    gone, errors = metric(server, pattern % "disconnected"), metric(server, pattern % "500")
    log_before = len(server.text())
    body = json.dumps({"image": GOOD_IMAGE, "tasks": ["a"]}).encode()
    for _ in range(3):
        conn = raw_request(server, body[:100], len(body))
        time.sleep(0.2)  # the server is reading the body
        conn.close()
    deadline = time.monotonic() + 30
    while metric(server, pattern % "disconnected") < gone + 3:
        assert time.monotonic() < deadline, server.text()[log_before:]
        time.sleep(0.05)
    assert metric(server, pattern % "500") == errors
    log = server.text()[log_before:]
    lines = re.findall(r".*hung up.*", log)
    assert len(lines) == 3, log
    assert re.search(r"client 127\.0\.0\.1:\d+ hung up before its answer: POST /v1/predict, "
                     rf"100 of {len(body)} body bytes received$", lines[0]), lines  # fmt: skip
    assert "Traceback" not in log and "ClientDisconnect" not in log, log
    assert post_json(server.http, GOOD_IMAGE, ["wash the dishes"]).status_code == 200


def mutations(rng: np.random.Generator, count: int):
    """`count` requests, each a valid one mutated at random: (what, httpx keyword arguments)."""
    image = png(36, 40, seed=60)
    values = [None, True, -1, 0, 2.5, 1e308, 10**30, "", "x" * 200, "\u00e9\u4e2d\U0001f600",
              "\x00\x01", [], {}, [[["a"]]], ["a"] * 70, {"tasks": ["a"]}]  # fmt: skip

    def body():
        fields = {"image": image_b64(image), "tasks": ["wash the dishes", "open fridge"]}
        if rng.random() < 0.3:
            fields["sigma_bound"] = 1.5
        return fields

    for _ in range(count):
        kind = rng.integers(8)
        fields = body()
        if kind == 0:  # a field's value replaced
            key = rng.choice(sorted(fields) + ["other"])
            fields[key] = values[rng.integers(len(values))]
            yield "field value", dict(json=fields)
        elif kind == 1:  # random code points (surrogates included) in or as a task
            points = rng.integers(0, 0x110000, rng.integers(1, 6))
            if rng.random() < 0.7:  # mostly surrogates: each new text costs a text-tower pass
                points[0] = rng.integers(0xD800, 0xE000)
            task = "".join(chr(int(p)) for p in rng.permutation(points))
            if rng.random() < 0.5:
                task = "wash the dishes" + task
            text = json.dumps({**fields, "tasks": [task]})  # escaped: a surrogate survives
            yield "task text", dict(content=text.encode(), headers=JSON)
        elif kind in (2, 3):  # bytes of the JSON body flipped, dropped, inserted, cut
            data = bytearray(json.dumps(fields).encode())
            for _ in range(rng.integers(1, 8)):
                at = int(rng.integers(len(data)))
                op = rng.integers(4)
                if op == 0:
                    data[at] = int(rng.integers(256))
                elif op == 1:
                    del data[at]
                elif op == 2:
                    data.insert(at, int(rng.choice(list(b'{}[]",:\\\x00\xff9e-'))))
                else:
                    data = data[:at]
                    break
            yield "body bytes", dict(content=bytes(data), headers=JSON)
        elif kind == 4:  # bytes of the image file changed, then sent well-formed
            data = bytearray(image)
            for _ in range(rng.integers(1, 6)):
                data[int(rng.integers(len(data)))] = int(rng.integers(256))
            if rng.random() < 0.3:
                data = data[: int(rng.integers(len(data)))]
            yield "image bytes", dict(json={**fields, "image": image_b64(bytes(data))})
        elif kind == 5:  # a multipart form, changed
            data = {"tasks": json.dumps(fields["tasks"])}
            files = {"image": ("k.png", image)}
            change = rng.integers(4)
            if change == 0:
                data["tasks"] = bytes(rng.integers(0, 256, 12, dtype=np.uint8))
            elif change == 1:
                files = {"image": ("k.png", bytes(rng.integers(0, 256, 50, dtype=np.uint8)))}
            elif change == 2:
                data["tasks"] = "[" * int(rng.integers(1, 3000))
            else:
                data["sigma_bound"] = str(values[rng.integers(len(values))])
            yield "multipart", dict(data=data, files=files)
        elif kind == 6:  # a random content type, or none
            types = ["text/plain", "application/json; charset=latin-1", "", "multipart/form-data",
                     "application/x-www-form-urlencoded", "image/png"]  # fmt: skip
            header = types[rng.integers(len(types))]
            yield (
                "content type",
                dict(content=json.dumps(fields).encode(), headers={"content-type": header}),
            )
        else:  # nesting, or a body that is not an object
            depth = int(rng.integers(1, 5000))
            texts = [raw_json(nested(depth))["content"], b"[" * depth, b"null", b"1e999",
                     json.dumps([fields]).encode()]  # fmt: skip
            yield "nesting", dict(content=texts[rng.integers(len(texts))], headers=JSON)


def test_fuzz_every_answer_is_200_or_4xx_and_the_server_goes_on(server, predictor):
    rng = np.random.default_rng(27)
    errors = metric(server, r'slap_requests_total\{endpoint="[^"]+",status="5\d\d"\}')
    statuses = collections.Counter()
    start = time.monotonic()
    for what, request in mutations(rng, 300):
        route = "/v1/task-obstacle" if rng.random() < 0.3 else "/v1/predict"
        reply = server.http.post(route, **request)
        statuses[reply.status_code] += 1
        assert reply.status_code == 200 or 400 <= reply.status_code < 500, (what, reply.text)
        assert reply.status_code == 200 or "error" in reply.json(), (what, reply.text)
    assert statuses[200] > 10 and len(statuses) >= 4, statuses  # 200s and three kinds of 4xx
    assert metric(server, r'slap_requests_total\{endpoint="[^"]+",status="5\d\d"\}') == errors
    data = png(40, 40, seed=61)
    mean, sigma = predictor.predict(decoded(data), TASKS)
    reply = post_json(server.http, image_b64(data), TASKS)
    assert reply.status_code == 200
    got_mean, got_sigma = regions_array(reply.json())
    np.testing.assert_allclose(got_mean, mean[0].numpy(), rtol=0, atol=ALONE)
    assert time.monotonic() - start < 120


# =============================================================================
# Timeouts and the keep-alive limit (a server of this process, with short limits)
# =============================================================================

HEAD_S, BODY_S = 1.0, 1.5


@pytest.fixture(scope="module")
def strict(export):
    """`python -m slapjax.export.serve`'s server, built by its flags, on a thread of this
    process: a request's head within 1 s, its body within 1.5 s, 3 requests a connection."""
    argv = ["--export", str(export), "--port", "0", "--max-batch", "1", "--log-level", "warning",
            "--header-timeout-s", str(HEAD_S), "--body-timeout-s", str(BODY_S),
            "--keep-alive-s", "2", "--max-requests-per-connection", "3"]  # fmt: skip
    server = serve.make_server(serve.build_parser().parse_args(argv))
    thread = threading.Thread(target=server.run, name="strict-server", daemon=True)
    thread.start()
    deadline = time.monotonic() + 120
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline
        time.sleep(0.02)
    host, port = server.servers[0].sockets[0].getsockname()[:2]
    server.url = f"http://{host}:{port}"
    server.http = httpx.Client(base_url=server.url, timeout=60)
    while server.http.get("/healthz").status_code != 200:
        assert server.service.state in ("loading", "ready") and time.monotonic() < deadline
        time.sleep(0.05)
    yield server
    server.http.close()
    server.should_exit = True
    thread.join(timeout=60)


def read_all(conn: socket.socket) -> tuple[bytes, float]:
    """Everything the server sends until it closes the connection, and when it closed."""
    start, got = time.monotonic(), b""
    while chunk := conn.recv(1 << 16):
        got += chunk
    conn.close()
    return got, time.monotonic() - start


def test_a_slow_request_head_is_a_408_and_an_idle_connection_is_closed(strict):
    timeouts = metric(strict, r'slap_connection_timeouts_total\{phase="head"\}')
    host, port = strict.url.removeprefix("http://").split(":")
    conn = socket.create_connection((host, int(port)), timeout=30)
    conn.sendall(b"POST /v1/predict HTTP/1.1\r\nhost: x\r\ncontent-")  # and no more
    reply, seconds = read_all(conn)
    assert reply.startswith(b"HTTP/1.1 408 "), reply
    assert json.loads(reply.split(b"\r\n\r\n", 1)[1]) == {
        "error": "request head not complete within 1 s; the connection is closed"
    }
    assert HEAD_S - 0.1 < seconds < HEAD_S + 5
    # A head sent a byte at a time gains nothing: the clock runs from its first byte.
    conn = socket.create_connection((host, int(port)), timeout=30)
    start = time.monotonic()
    with contextlib.suppress(OSError):  # the server may close while we still write
        for byte in b"GET /healthz HTTP/1.1\r\nhost: x\r\n\r\n":
            conn.sendall(bytes([byte]))
            time.sleep(0.1)
    assert time.monotonic() - start < HEAD_S + 5  # closed well before the 3.6 s it needed
    conn.close()
    # A connection on which nothing is asked is closed, silently.
    conn = socket.create_connection((host, int(port)), timeout=30)
    assert read_all(conn)[0] == b""
    assert metric(strict, r'slap_connection_timeouts_total\{phase="head"\}') == timeouts + 2
    assert strict.http.get("/healthz").status_code == 200


def test_a_slow_body_is_a_408_and_closes_its_connection(strict):
    body = json.dumps({"image": GOOD_IMAGE, "tasks": ["a"]}).encode()
    conn = raw_request(strict, body[:50], len(body))
    reply, seconds = read_all(conn)
    assert reply.startswith(b"HTTP/1.1 408 "), reply
    assert b"connection: close" in reply.lower()
    assert json.loads(reply.split(b"\r\n\r\n", 1)[1]) == {
        "error": f"body: not received within 1.5 s (50 of {len(body)} bytes came); "
        "the connection is closed"
    }
    assert BODY_S - 0.1 < seconds < BODY_S + 5
    # A route that never reads its body (a 405 here) answers at once; the trickle that
    # follows is cut off a second after the body's deadline.
    conn = raw_request(strict, b"ab", 1000, path="/healthz")
    start, reply = time.monotonic(), b""
    with contextlib.suppress(OSError):
        while chunk := conn.recv(1 << 16):
            reply += chunk
            conn.sendall(b"x")
    conn.close()
    assert reply.startswith(b"HTTP/1.1 405 ")
    assert time.monotonic() - start < BODY_S + 5
    assert metric(strict, r'slap_connection_timeouts_total\{phase="body"\}') >= 1
    assert metric(strict, r'slap_requests_total\{endpoint="/v1/predict",status="408"\}') >= 1


def test_a_client_gone_while_its_batch_runs_is_counted_as_such(strict, monkeypatch):
    pattern = r'slap_requests_total\{endpoint="/v1/predict",status="%s"\}'
    gone, answered = metric(strict, pattern % "disconnected"), metric(strict, pattern % "200")
    real, started = strict.service.predictor.predict_each, threading.Event()

    def slow(*args, **kwargs):  # the forward pass takes a while: the client leaves meanwhile
        started.set()
        time.sleep(0.5)
        return real(*args, **kwargs)

    monkeypatch.setattr(strict.service.predictor, "predict_each", slow)
    body = json.dumps({"image": GOOD_IMAGE, "tasks": ["a"]}).encode()
    conn = raw_request(strict, body, len(body))  # the whole request
    assert started.wait(30)
    conn.close()
    deadline = time.monotonic() + 30
    while metric(strict, pattern % "disconnected") < gone + 1:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert metric(strict, pattern % "200") == answered  # not counted as answered
    monkeypatch.undo()
    assert post_json(strict.http, GOOD_IMAGE, ["a"]).status_code == 200


def test_bytes_that_are_not_http_get_a_json_400(strict):
    host, port = strict.url.removeprefix("http://").split(":")
    conn = socket.create_connection((host, int(port)), timeout=30)
    conn.sendall(b"\x16\x03\x01 this is no HTTP\r\n\r\n")  # e.g. TLS spoken to plain HTTP
    reply, _ = read_all(conn)
    assert reply.startswith(b"HTTP/1.1 400 "), reply
    error = json.loads(reply.split(b"\r\n\r\n", 1)[1])["error"]
    assert error.startswith("not a valid HTTP request (Invalid HTTP request received.)"), error


def test_a_connection_carries_at_most_max_requests(strict):
    with httpx.Client(base_url=strict.url, timeout=30) as client:
        replies = [client.get("/healthz") for _ in range(7)]
    assert all(r.status_code == 200 for r in replies)
    closes = [r.headers.get("connection") == "close" for r in replies]
    assert closes == [False, False, True, False, False, True, False]


def test_metrics_count_requests_batches_and_text_cache_hits(server):
    before = metric(server, "slap_text_cache_hits_total")
    misses = metric(server, "slap_text_cache_misses_total")
    image = image_b64(png(32, 32, seed=8))
    assert (
        post_json(server.http, image, ["a task seen once", "a task seen twice"]).status_code == 200
    )
    assert post_json(server.http, image, ["a task seen twice"]).status_code == 200
    assert metric(server, "slap_text_cache_hits_total") - before == 1
    assert metric(server, "slap_text_cache_misses_total") - misses == 2
    text = server.http.get("/metrics").text
    for name in ("slap_request_seconds_bucket", "slap_batch_size_bucket",
                 "slap_forward_seconds", "slap_text_cache_entries", "slap_queue_depth",
                 "slap_in_flight_requests"):  # fmt: skip
        assert f"\n{name}" in text, name
    assert metric(server, "slap_ready") == 1
    assert metric(server, r'slap_requests_total\{endpoint="/v1/predict",status="200"\}') > 10


# =============================================================================
# The pieces, in this process
# =============================================================================


def test_predict_each_gives_predicts_rows(predictor):
    images = image_array(5 * 32, 32, seed=20).reshape(5, 32, 32, 3)
    lists = [TASKS[:1], TASKS, TASKS[1:3], ["one more task"], TASKS[::-1]]
    out = predictor.predict_each(images, lists)
    for b, (mean, sigma) in enumerate(out):
        ref_mean, ref_sigma = predictor.predict(images[b], lists[b])
        assert mean.shape == (len(lists[b]), 3) and sigma.shape == (len(lists[b]),)
        np.testing.assert_allclose(mean.numpy(), ref_mean[0].numpy(), rtol=0, atol=BATCHED)
        np.testing.assert_allclose(sigma.numpy(), ref_sigma[0].numpy(), rtol=0, atol=BATCHED)
    # One image: the very same computation as predict.
    mean, sigma = predictor.predict_each(images[:1], [TASKS])[0]
    ref_mean, ref_sigma = predictor.predict(images[:1], TASKS)
    assert bool((mean == ref_mean[0]).all()) and bool((sigma == ref_sigma[0]).all())
    with pytest.raises(ValueError, match="at least one task"):
        predictor.predict_each(images[:2], [TASKS, []])
    with pytest.raises(ValueError, match="2 images and 1 task lists"):
        predictor.predict_each(images[:2], [TASKS])


def test_a_bounded_text_cache_evicts_and_still_answers(export, predictor):
    cache = TextCache(2)
    bounded = tp.SlapPredictor.from_export(export, verify_checksums=False, text_cache=cache)
    texts = ["a", "b", "c", "a"]  # more distinct strings than the cache holds, in one call
    np.testing.assert_array_equal(
        bounded.text_embeddings(texts).numpy(), predictor.text_embeddings(texts).numpy()
    )
    assert list(cache) == ["b", "c"] and (cache.hits, cache.misses) == (0, 3)
    bounded.text_embeddings(["b", "d"])  # b is used again, so c is the one evicted
    assert list(cache) == ["b", "d"] and (cache.hits, cache.misses) == (1, 4)


def test_mixture_exports_answer_modes():
    # (head.json's "modes" is read by the predictor: tests/test_modes_export.py.)
    # K = 2: two modes 2 m apart on the y axis, equal weights; a third with weight 0 (padding).
    weight = np.array([[0.5, 0.5, 0.0]])
    mean = np.array([[[1.0, 1.0, 0.2], [1.0, -1.0, 0.4], [9.0, 9.0, 9.0]]])
    sigma = np.array([[0.3, 0.3, 1.0]])
    (region,) = answers.regions(["get a plate"], (weight, mean, sigma))
    assert region["task"] == "get a plate" and len(region["modes"]) == 2
    assert region["modes"][1] == {"weight": 0.5, "mean": [1.0, -1.0, 0.4], "sigma": 0.3}
    np.testing.assert_allclose(region["mean"], [1.0, 0.0, 0.3])
    # Per axis: 0.3^2 from each mode, plus the offsets' (1 m in y) half-trace 0.5.
    assert region["sigma"] == pytest.approx(np.sqrt(0.09 + 0.5))
    # One mode: the moment match is that mode.
    centre, spread = answers.moment_match([1.0], [[0.5, 0.1, 0.0]], [0.2])
    np.testing.assert_allclose(centre, [0.5, 0.1, 0.0])
    assert spread == pytest.approx(0.2)
    # The obstacle bounds every weighted mode's disc.
    answer = answers.task_obstacle(["get a plate"], (weight, mean, sigma), sigma_bound=2.0)
    expected = obstacles.task_obstacle(mean[0, :2], sigma[0, :2], sigma_bound=2.0)
    np.testing.assert_allclose(answer["polygon"], expected.hull)
    # Modes are listed heaviest first (ties in the head's order).
    (region,) = answers.regions(["x"], (weight[:, [2, 1, 0]] + [[0.1, 0, -0.1]], mean, sigma))
    assert [m["weight"] for m in region["modes"]] == pytest.approx([0.5, 0.4, 0.1])
    assert region["modes"][0]["mean"] == [1.0, -1.0, 0.4]


def test_batcher_waits_only_for_requests_on_their_way():
    calls = []

    def run_batch(images, task_lists):
        calls.append(len(images))
        if "fail" in task_lists[0]:
            raise RuntimeError("the device failed")
        return [(image, tasks) for image, tasks in zip(images, task_lists, strict=True)]

    async def scenario():
        batcher = Batcher(run_batch, max_batch=3, max_wait_s=5.0, max_queue=4)
        batcher.start()
        start = time.monotonic()  # a lone request goes at once, not after max_wait
        assert await batcher.submit(1, ["a"]) == (1, ["a"])
        assert time.monotonic() - start < 2.0 and calls == [1]
        with batcher.coming():  # one more request on its way: the first waits for it
            start = time.monotonic()
            first = asyncio.ensure_future(batcher.submit(2, ["b"]))
            await asyncio.sleep(0.1)
            second = asyncio.ensure_future(batcher.submit(3, ["c"]))
            await asyncio.sleep(0)
        # ... and goes with it as soon as nothing else is on its way.
        assert await asyncio.gather(first, second) == [(2, ["b"]), (3, ["c"])]
        assert 0.1 <= time.monotonic() - start < 2.0 and calls == [1, 2]
        jobs = [asyncio.ensure_future(batcher.submit(i, ["d"])) for i in range(4)]
        assert [j[0] for j in await asyncio.gather(*jobs)] == [0, 1, 2, 3]
        assert calls[2:] == [3, 1]  # at most max_batch at a time
        with pytest.raises(RuntimeError, match="the device failed"):
            await batcher.submit(0, ["fail"])
        assert await batcher.submit(5, ["e"]) == (5, ["e"])  # and it goes on
        with batcher.coming():  # the queue is full: refused
            jobs = [asyncio.ensure_future(batcher.submit(i, ["f"])) for i in range(6)]
            await asyncio.sleep(0.01)
            refused = [j for j in jobs if j.done() and isinstance(j.exception(), Overloaded)]
            assert len(refused) >= 1
        await batcher.stop()  # answers every job it had queued
        assert all(j.done() for j in jobs)

    asyncio.run(scenario())


def test_a_broken_or_missing_export_stops_the_server(export, tmp_path, capsys):
    assert serve.main(["--export", str(tmp_path / "nowhere")]) == 2
    assert "export folder does not exist" in capsys.readouterr().err
    broken = tmp_path / "broken"
    shutil.copytree(export, broken)
    (broken / "head.safetensors").unlink()
    # What the server's loading thread does; `on_failure` makes the server exit with 2.
    service = Service(Options(export=str(broken)), Metrics())
    failures = []
    service.on_failure = lambda: failures.append(service.error)
    service.load()
    assert service.state == "failed" and len(failures) == 1
    assert re.search(r"ExportError: .*head\.safetensors: missing", service.error)
    with pytest.raises(RequestError, match="failed to load: ExportError") as refused:
        service.require_ready()
    assert refused.value.status == 503


def test_a_non_finite_region_is_a_500_naming_the_task_and_the_service_goes_on(export, monkeypatch):
    asgi_app, service = create_app(Options(export=str(export), max_batch=4))
    poison, good = image_array(32, 32, seed=40), image_array(32, 32, seed=41)
    with TestClient(asgi_app) as client:
        deadline = time.monotonic() + 120
        while client.get("/healthz").status_code != 200:
            # it may turn ready between the /healthz answer and this look
            assert service.state in ("loading", "ready"), service.error
            assert time.monotonic() < deadline
            time.sleep(0.05)
        # A model that is NaN for one image only (the head, on that image's embedding).
        e_poison = service.predictor.image_embeddings(poison)[0]
        real = service.predictor.head.forward

        def forward(e_v, e_l):
            mean, sigma = real(e_v, e_l)
            hit = (e_v - e_poison).abs().amax(dim=-1) < 1e-4
            return mean.masked_fill(hit[:, None, None], float("nan")), sigma

        monkeypatch.setattr(service.predictor.head, "forward", forward)
        reply = post_json(client, image_b64(encode(poison)), ["cut bread", "wash the dishes"])
        assert reply.status_code == 500, reply.text
        assert reply.json()["error"] == (
            "tasks[0]: the model gave a non-finite mean or sigma for this image and task "
            "'cut bread'; no region is served"
        )
        # It goes on: another image is answered, and in a batch with the bad one as well.
        reply = post_json(client, image_b64(encode(good)), ["wash the dishes"])
        assert reply.status_code == 200 and np.isfinite(regions_array(reply.json())[0]).all()
        bad_answer, good_answer = service.run_batch([poison, good], [["a"], ["b", "c"]])
        assert isinstance(bad_answer, tp.NonFiniteError) and bad_answer.task == "a"
        assert good_answer[0].shape == (2, 3) and np.isfinite(good_answer[0]).all()
        assert client.get("/healthz").status_code == 200


def test_a_model_non_finite_at_warm_up_never_becomes_ready(export, tmp_path):
    broken = tmp_path / "overflowing"
    shutil.copytree(export, broken)
    head = load_file(str(broken / "head.safetensors"))
    head["out.weight"].fill_(3e38)  # finite weights, whose regions overflow
    save_file(head, str(broken / "head.safetensors"))
    writer.write_manifest(broken)
    service = Service(Options(export=str(broken)), Metrics())
    service.load()
    assert service.state == "failed"
    assert re.match(r"NonFiniteError: image 0, task 'warm up': the model gave a non-finite",
                    service.error)  # fmt: skip


# =============================================================================
# Shutdown (last: it stops the module's server)
# =============================================================================


def test_sigterm_during_a_burst_loses_no_accepted_request(server, predictor):
    data = png(150, 200, seed=30)  # decoded and resized on a thread: requests are in flight
    tasks = TASKS[:2]
    mean, sigma = predictor.predict(decoded(data), tasks)
    image = image_b64(data)
    answered_before = served_predictions(server)
    hung_up_before = metric(server, r'slap_requests_total\{endpoint="/v1/.*status="disconnected"')
    outcomes, lock, stop = [], threading.Lock(), threading.Event()

    # One request surely in flight at the signal: only half its body is sent before it.
    body = json.dumps({"image": image, "tasks": tasks}).encode()
    host, port = server.url.removeprefix("http://").split(":")
    slow = socket.create_connection((host, int(port)), timeout=60)
    head = f"POST /v1/predict HTTP/1.1\r\nhost: {host}\r\ncontent-type: application/json\r\n"
    slow.sendall(f"{head}content-length: {len(body)}\r\n\r\n".encode() + body[: len(body) // 2])
    deadline = time.monotonic() + 60
    while metric(server, "slap_in_flight_requests") < 2:  # it, and this /metrics request
        assert time.monotonic() < deadline
        time.sleep(0.01)

    def client():
        with httpx.Client(base_url=server.url, timeout=60) as session:
            while not stop.is_set():
                try:
                    reply = post_json(session, image, tasks)
                except (httpx.ConnectError, httpx.RemoteProtocolError, httpx.ReadError,
                        httpx.WriteError) as e:  # fmt: skip
                    # Refused, or closed before the server took the request (the counts in
                    # the server's log, checked below, tell an accepted request lost).
                    with lock:
                        outcomes.append(("closed", repr(e)))
                    if isinstance(e, httpx.ConnectError):
                        return  # the server no longer listens
                    continue
                with lock:
                    outcomes.append((reply.status_code, reply.json()))

    threads = [threading.Thread(target=client, daemon=True) for _ in range(12)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 60
    while sum(o[0] == 200 for o in outcomes) < 30:
        assert time.monotonic() < deadline, outcomes[:3]
        time.sleep(0.01)
    server.process.send_signal(signal.SIGTERM)
    time.sleep(0.5)  # the server is draining: it waits for this request's body
    slow.sendall(body[len(body) // 2 :])
    reply = b""
    while chunk := slow.recv(1 << 16):  # until the server closes the connection
        reply += chunk
    slow.close()
    assert reply.startswith(b"HTTP/1.1 200"), reply[:300]
    outcomes.append((200, json.loads(reply.split(b"\r\n\r\n", 1)[1])))
    assert server.process.wait(timeout=120) == 0
    stop.set()
    for t in threads:
        t.join(timeout=60)

    ok = [o[1] for o in outcomes if o[0] == 200]
    assert {o[0] for o in outcomes} <= {200, "closed"}, [o for o in outcomes if o[0] != 200][:3]
    atol = max(BATCHED, server.atol)
    for answer in ok:
        got_mean, got_sigma = regions_array(answer)
        np.testing.assert_allclose(got_mean, mean[0].numpy(), rtol=0, atol=atol)
        np.testing.assert_allclose(got_sigma, sigma[0].numpy(), rtol=0, atol=atol)
    log = server.text()
    found = re.search(r"stopped: (\d+) prediction request\(s\) accepted, (\d+) answered "
                      r"\((\d+) in flight at the signal\), (\d+) client\(s\) hung up",
                      log)  # fmt: skip
    assert found, log[-3000:]
    accepted, answered, in_flight, hung_up = (int(g) for g in found.groups())
    assert hung_up == hung_up_before  # no client of this test hung up
    assert accepted == answered + hung_up, "an accepted request was not answered"
    assert answered == answered_before + len(ok), "an answer did not reach its client"
    assert in_flight >= 1  # at least the slow request
    assert "JAX IMPORT ATTEMPTED" not in log and "JAX MODULES AT EXIT: []" in log
