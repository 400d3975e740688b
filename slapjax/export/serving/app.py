"""The FastAPI app: its routes, the model's life (loading, warm-up, ready, draining), errors.

    asgi_app, service = create_app(Options(export="runs/synthetic/export"))

The app answers from the moment it listens: the model loads on a background thread (torch
and transformers, or onnxruntime with `Options.backend` "onnxruntime", are imported there,
not when this module is), and until it has loaded and run a warm-up batch `/healthz` and
both prediction routes answer 503. Every request-borne problem is a `RequestError` answered
with its 4xx; a client that hangs up before its answer (mid-body, or while its batch runs) is
no error of ours either: it is logged in one line and counted in /metrics as
status="disconnected" (metrics.py, connections.py). Anything else a request triggers is a 500
naming the error (uvicorn logs its traceback), and the process goes on.

Task strings pass the predictor's own rule as well (`torch_predictor.check_tasks`: nothing
left once cleaned, e.g. "&nbsp;", is a 422 naming `tasks[i]`). A region the model answers
with NaN or infinity is never sent: that request gets a 500 naming its task, the other
requests of its batch are answered (their images are run again one at a time), and the
service goes on.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import threading
import time

import numpy as np
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException
from starlette.requests import ClientDisconnect

from slapjax import obstacles
from slapjax.export.serving import answers
from slapjax.export.serving.batcher import Batcher, Overloaded, TextCache
from slapjax.export.serving.inputs import (
    OBSTACLE_FIELDS,
    PREDICT_FIELDS,
    Limits,
    RequestError,
    check_sigma_bound,
    check_tasks,
    decode_image,
    parse_query,
    read_body,
)
from slapjax.export.serving.metrics import Metrics, MetricsMiddleware

log = logging.getLogger("slapjax.serve")

WARMUP_TASK = "warm up"
# Images up to this size decode on the event loop: a thread hop costs more than the decode
# (a 64 px PNG: tens of microseconds); larger ones decode on a worker thread.
INLINE_DECODE_BYTES = 64 << 10


@dataclasses.dataclass(frozen=True)
class Options:
    """Everything `python -m slapjax.export.serve` sets (its flags have the same names)."""

    export: str
    backend: str = "torch"  # or "onnxruntime": the export's ONNX graphs (BACKENDS)
    device: str = "cpu"
    max_batch: int = 32
    max_wait_ms: float = 5.0
    max_queue: int = 1024
    text_cache: int = 4096
    threads: int = 0  # torch's (or onnxruntime's) intra-op threads; 0: its default
    verify_checksums: bool = True
    limits: Limits = dataclasses.field(default_factory=Limits)


BACKENDS = ("torch", "onnxruntime")


class _NotYet(Exception):
    """Stands for export_folder.NonFiniteError until the loading thread imports it."""


class Service:
    """The loaded model and the service's state: loading -> ready -> draining (or failed)."""

    def __init__(self, options: Options, metrics: Metrics):
        self.options = options
        self.metrics = metrics
        self.state = "loading"
        self.error: str | None = None
        self.predictor = None
        self.crop = None  # export_folder.square_crop, once imported
        self.check_tasks = None  # export_folder.check_tasks, once imported
        self.non_finite: type[Exception] = _NotYet  # then export_folder.NonFiniteError
        self.modes = 1
        self.heading = False  # whether the export answers headings (head.json "heading")
        self.warmup_s: float | None = None
        self.cache = TextCache(options.text_cache)
        self.batcher: Batcher | None = None
        self.traffic: MetricsMiddleware | None = None  # its accepted/answered counts
        self.on_failure = lambda: None  # the server sets it: stop with an error

    # ------------------------------------------------------------------ loading

    def load(self) -> None:
        """Loads the export and runs the warm-up (on its own thread); then `ready`."""
        try:
            start = time.perf_counter()
            from slapjax.export import export_folder

            predictor = self._load_predictor()
            self.modes = predictor.modes  # head.json's "modes"; 1 without it
            self.heading = bool(getattr(predictor, "heading", False))
            self.predictor, self.crop = predictor, export_folder.square_crop
            self.check_tasks = export_folder.check_tasks
            self.non_finite = export_folder.NonFiniteError
            loaded = time.perf_counter()
            # Warm-up: the first forward passes at the two batch sizes that matter (not
            # counted in the metrics; the cache is emptied after).
            size = predictor.image_size
            for batch in sorted({1, self.options.max_batch}):
                blank = np.zeros((batch, size, size, 3), np.uint8)
                predictor.predict_each(blank, [[WARMUP_TASK]] * batch)
            self.cache.reset()
            self.warmup_s = time.perf_counter() - loaded
            log.info(
                "loaded %s in %.1f s (warm-up %.2f s), image size %d, %d mode(s), backend %s, "
                "device %s", self.options.export, loaded - start, self.warmup_s, size,
                self.modes, self.options.backend, self.options.device,
            )  # fmt: skip
            if self.state == "loading":
                self.state = "ready"
                self.metrics.ready.set(1)
        except Exception as e:
            self.state, self.error = "failed", f"{type(e).__name__}: {e}"
            log.error("cannot serve %s: %s", self.options.export, self.error)
            self.on_failure()

    def _load_predictor(self):
        """The export's predictor for `options.backend` (torch or onnxruntime, imported here
        on the loading thread), with the service's bounded text cache."""
        options = self.options
        if options.backend == "onnxruntime":
            from slapjax.export import onnx_predictor

            return onnx_predictor.OnnxPredictor.from_export(
                options.export,
                device=options.device,
                verify_checksums=options.verify_checksums,
                text_cache=self.cache,
                threads=options.threads,
            )
        if options.backend != "torch":
            raise ValueError(f"backend {options.backend!r}: choose one of {', '.join(BACKENDS)}")
        import torch
        import transformers

        from slapjax.export import torch_predictor

        transformers.utils.logging.disable_progress_bar()  # the weight-loading bar
        if options.threads:
            torch.set_num_threads(options.threads)
        return torch_predictor.SlapPredictor.from_export(
            options.export,
            device=options.device,
            verify_checksums=options.verify_checksums,
            text_cache=self.cache,
        )

    def drain(self) -> None:
        """SIGTERM: no longer ready (load balancers stop sending), in-flight work finishes."""
        self.state = "draining"
        self.metrics.ready.set(0)

    # ------------------------------------------------------------------ batches

    def run_batch(self, images: list[np.ndarray], task_lists: list[list[str]]) -> list:
        """One forward pass (on the batcher's thread) -> numpy outputs per image.

        When the batch holds a non-finite region, each image runs again alone: its answer is
        then its outputs or, for the image whose region is not finite, the NonFiniteError.
        """
        hits, misses = self.cache.hits, self.cache.misses
        try:
            outputs = self._predict_each(np.stack(images), task_lists)
        except self.non_finite:
            pairs = zip(images, task_lists, strict=True)
            outputs = [self._alone(image, tasks) for image, tasks in pairs]
        self.metrics.cache_hits.inc(self.cache.hits - hits)
        self.metrics.cache_misses.inc(self.cache.misses - misses)
        self.metrics.cache_entries.set(len(self.cache))
        return [out if isinstance(out, Exception) else tuple(map(_numpy, out)) for out in outputs]

    def _predict_each(self, images, task_lists):
        if self.heading:  # then each image's outputs end with its heading
            return self.predictor.predict_each(images, task_lists, with_heading=True)
        return self.predictor.predict_each(images, task_lists)

    def _alone(self, image: np.ndarray, tasks: list[str]):
        try:
            return self._predict_each(image[None], [tasks])[0]
        except self.non_finite as e:
            return e

    def on_batch(self, size: int, seconds: float) -> None:
        self.metrics.batch_size.observe(size)
        self.metrics.forward.observe(seconds)
        self.metrics.queue_depth.set(self.batcher.depth)

    # ------------------------------------------------------------------ requests

    def require_ready(self) -> None:
        if self.state == "loading":
            raise RequestError(503, "the model is still loading; retry shortly")
        if self.state == "failed":
            raise RequestError(503, f"the model failed to load: {self.error}")

    async def answer(self, request: Request, fields: frozenset[str]):
        """Reads, checks and decodes one request, then waits for its batch's rows."""
        self.require_ready()
        limits = self.options.limits
        with self.batcher.coming():
            body = await read_body(request, limits)
            query = await parse_query(request, body, fields, limits)
            tasks = check_tasks(query.tasks, limits)
            try:  # the predictor's rule too: no text left once cleaned ("&nbsp;")
                tasks = self.check_tasks(tasks)
            except ValueError as e:
                raise RequestError(422, str(e)) from None
            sigma_bound = check_sigma_bound(query.sigma_bound, limits, obstacles.SIGMA_BOUND)
            if len(query.image) <= INLINE_DECODE_BYTES:
                image = self._decode(query.image)
            else:
                image = await run_in_threadpool(self._decode, query.image)
        try:
            output = await self.batcher.submit(image, tasks)
        except Overloaded as e:
            raise RequestError(503, f"overloaded: {e}") from None
        if isinstance(output, self.non_finite):  # never a NaN in an answer
            log.error("no region served: %s", output)
            raise RequestError(
                500,
                f"tasks[{tasks.index(output.task)}]: the model gave a non-finite mean or sigma "
                f"for this image and task {output.task!r}; no region is served",
            )
        return tasks, output, sigma_bound

    def _decode(self, data: bytes) -> np.ndarray:
        return self.crop(decode_image(data, self.options.limits), self.predictor.image_size)


def _numpy(value) -> np.ndarray:
    """A torch tensor (any device) or onnxruntime's numpy array, as float32 numpy."""
    if hasattr(value, "cpu"):
        return value.float().cpu().numpy()
    return np.asarray(value, np.float32)


def create_app(options: Options) -> tuple[MetricsMiddleware, Service]:
    """The ASGI app to serve (FastAPI inside the metrics middleware) and its Service."""
    metrics = Metrics()
    metrics.backend.info({"backend": options.backend, "device": str(options.device)})
    service = Service(options, metrics)

    @contextlib.asynccontextmanager
    async def lifespan(app):
        service.batcher = Batcher(
            service.run_batch,
            max_batch=options.max_batch,
            max_wait_s=options.max_wait_ms / 1000,
            max_queue=options.max_queue,
            on_batch=service.on_batch,
        )
        service.batcher.start()
        threading.Thread(target=service.load, name="slap-load", daemon=True).start()
        yield
        await service.batcher.stop()  # every queued job is answered first

    app = FastAPI(title="SLAP", lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url=None)

    @app.exception_handler(RequestError)
    async def refused(request, e: RequestError):
        headers = {"Retry-After": "1"} if e.status == 503 else {}
        if e.close:
            headers["Connection"] = "close"
        return JSONResponse({"error": e.message}, status_code=e.status, headers=headers)

    @app.exception_handler(ClientDisconnect)
    async def gone(request, e: ClientDisconnect):  # nobody reads it; the middleware logs it
        return Response(status_code=499)

    @app.exception_handler(HTTPException)
    async def http_error(request, e: HTTPException):  # 404, 405: the same JSON shape
        return JSONResponse({"error": str(e.detail)}, status_code=e.status_code)

    @app.exception_handler(Exception)
    async def failed(request, e: Exception):  # then re-raised by starlette, for uvicorn's log
        return JSONResponse({"error": f"internal error: {type(e).__name__}: {e}"}, 500)

    @app.get("/healthz")
    async def healthz():
        body = {"status": service.state}
        if service.state == "ready":
            body.update(
                export=options.export,
                backend=options.backend,
                device=options.device,
                image_size=service.predictor.image_size,
                modes=service.modes,
                **({"heading": True} if service.heading else {}),
                max_batch=options.max_batch,
                warmup_seconds=service.warmup_s,
            )
        elif service.state == "failed":
            body["error"] = service.error
        return JSONResponse(body, status_code=200 if service.state == "ready" else 503)

    @app.get("/metrics")
    async def prometheus():
        if service.batcher is not None:
            metrics.queue_depth.set(service.batcher.depth)
        data, content_type = metrics.render()
        return Response(data, media_type=content_type)

    @app.post("/v1/predict")
    async def predict(request: Request):
        tasks, output, _ = await service.answer(request, PREDICT_FIELDS)
        regions = answers.regions(tasks, output, service.heading)
        return JSONResponse({"frame": answers.FRAME, "regions": regions})

    @app.post("/v1/task-obstacle")
    async def task_obstacle(request: Request):
        tasks, output, sigma_bound = await service.answer(request, OBSTACLE_FIELDS)
        return JSONResponse(answers.task_obstacle(tasks, output, sigma_bound, service.heading))

    service.traffic = MetricsMiddleware(app, metrics)
    return service.traffic, service
