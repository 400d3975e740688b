"""A reference PyTorch service for an export: HTTP inference with dynamic batching, no JAX.

    python -m slapjax.export.serve --export runs/synthetic/export \\
        [--host 127.0.0.1 --port 8080 --device cpu|cuda --max-batch 32 --max-wait-ms 5]
        [--backend torch|onnxruntime]
    make serve EXPORT=runs/synthetic/export

    curl -s localhost:8080/v1/predict -H 'content-type: application/json' \\
        -d '{"image": "'"$(base64 -w0 kitchen.jpg)"'", "tasks": ["turn on the stove"]}'
    curl -s localhost:8080/v1/predict -F image=@kitchen.jpg -F 'tasks=["turn on the stove"]'

Routes:

    POST /v1/predict         {"image": "<base64 JPEG or PNG>", "tasks": ["...", ...]} (or a
                             multipart form: an `image` file and a `tasks` JSON list) ->
                             {"frame": "egocentric: origin at the camera, x forward, y left,
                             z up; metres", "regions": [{"task", "mean": [x, y, z], "sigma"}]}
                             in the order of the tasks (and "modes" per region for a mixture
                             export, below)
    POST /v1/task-obstacle   the same plus "sigma_bound" (default 2.0) -> {"frame",
                             "sigma_bound", "polygon": [[x, y], ...] (counter-clockwise),
                             "area", "regions"}: Algorithm 1, `slapjax.obstacles`
    GET  /healthz            200 {"status": "ready", ...} once the model is loaded and a
                             warm-up batch ran; 503 {"status": "loading" | "failed" |
                             "draining"} before, after a failed load, and after SIGTERM
    GET  /metrics            Prometheus text: requests by endpoint and status, latency,
                             batch sizes, forward time, queue depth, text-cache hits

Mixture exports (a run trained with `model.modes` = K > 1; head.json `"modes": K`): each
region also carries `"modes": [{"weight", "mean": [x, y, z], "sigma"}, ...]`, the K weighted
Gaussians heaviest first (weights sum to 1), and its `mean` and `sigma` are the mixture's
moment-matched single region; `/v1/task-obstacle` bounds every mode's disc (but those
lighter than slapjax.obstacles.MODE_MIN_WEIGHT, 0.05; each task keeps its heaviest) and
`/healthz` says `"modes": K`. An export with one mode (every export before mixtures)
answers exactly as before, without `modes`. For example, K = 2:

    {"task": "get a plate", "mean": [1.0, 0.0, 0.28], "sigma": 0.92,
     "modes": [{"weight": 0.6, "mean": [1.0, 1.0, 0.2], "sigma": 0.3},
               {"weight": 0.4, "mean": [1.0, -1.5, 0.4], "sigma": 0.3}]}

Heading exports (a run trained with `model.heading`; head.json `"heading"`): each region
(and each mode of a mixture) also carries `"heading": {"mean", "kappa"}`, the yaw to face in
the image's egocentric frame (radians, 0 = x forward, pi / 2 = y left) and the concentration
of a von Mises over it; a mixture region's is its heaviest mode's. `/healthz` then says
`"heading": true`. Exports without one answer exactly as before.

Batching: requests are decoded and centre-cropped as they arrive; the batcher puts up to
`--max-batch` images in one forward pass, waiting at most `--max-wait-ms` for companions and
only while other requests are on their way, so a lone client waits for nobody. Each request
keeps its own task list; every distinct task string of a batch runs the text tower at most
once, then stays in a bounded LRU (`--text-cache` strings). `--max-batch 1` turns batching off.

Limits (flags of the same names): body size (413), a body or image that cannot be read, JSON
nested deeper than `--max-json-depth`, task text that is not valid Unicode (a lone surrogate)
or a multipart field that is not UTF-8 (400), a body not received within `--body-timeout-s`
(408, and the connection is closed), another content type or image format, or an image mode
with no safe 8-bit reading (415; 16-bit PNGs are scaled, by `slapjax.images`, the rule of
every image reader of the project), an image too small or too large, no tasks, too many
tasks, a task string too long, a bad `sigma_bound`, an unknown field (422); 503 while loading
and when the queue holds `--max-queue` jobs. Errors are `{"error": "<what and why>"}`. A
request never stops the process, and a 500 is only ever the service's own fault (logged).

Connections (`serving/connections.py`): a request's head must arrive within
`--header-timeout-s` (10 s; then a 408 and the connection closes, or a silent close if
nothing came), a body the app does not read is cut off a second after `--body-timeout-s`
(30 s), an idle keep-alive connection closes after `--keep-alive-s` (5 s), and the answer to
the `--max-requests-per-connection`-th request (1000) closes its connection. A client that
hangs up before its answer (mid-body, say) is one log line and counted as
`status="disconnected"` in /metrics, not as an error; timeouts are counted in
`slap_connection_timeouts_total{phase}`.

Shutdown: on SIGTERM (or Ctrl-C) the server stops accepting connections, `/healthz` turns
503, every request already received is answered (up to `--graceful-timeout-s`), then the
process exits 0 and logs how many prediction requests it accepted and answered.

Why FastAPI on uvicorn rather than LitServe: the service must answer before the model exists
(503s and exact 4xx wording from the raw body), batch requests that each bring a different
number of tasks through one text cache, and drain on SIGTERM under its own rules; with
FastAPI and uvicorn (the stack LitServe itself builds on) that is one small batcher
(`serving/batcher.py`), with nothing hidden in a framework's worker processes.

Backends: `--backend torch` (the default) runs `torch_predictor.SlapPredictor`;
`--backend onnxruntime` runs `onnx_predictor.OnnxPredictor` on an export made with `--format
onnx` or `both` (no torch, no transformers imported). The routes, the answers (within 1e-4),
the batching and the errors are the same; `/healthz` and `/metrics` (`slap_backend_info`)
name the backend.

Needs fastapi, uvicorn, python-multipart and prometheus-client, and torch and transformers
(`pip install -e '.[torch,serve]'`) or onnxruntime (`'.[onnx,serve]'`); JAX is never
imported (tests/test_serve.py checks it).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
from pathlib import Path

import uvicorn

from slapjax.export.serving.app import BACKENDS, Options, Service, create_app
from slapjax.export.serving.connections import connection_class
from slapjax.export.serving.inputs import Limits

log = logging.getLogger("slapjax.serve")


class Server(uvicorn.Server):
    """uvicorn's server, which also logs its address and drains the service on SIGTERM."""

    def __init__(self, config: uvicorn.Config, service: Service):
        super().__init__(config)
        self.service = service
        self.exit_code = 0
        self.in_flight_at_stop: int | None = None
        service.on_failure = self.fail

    def fail(self) -> None:
        """The model could not be loaded: stop, exit 2 (called from the loading thread)."""
        self.exit_code = 2
        self.should_exit = True

    async def startup(self, sockets=None) -> None:
        await super().startup(sockets=sockets)
        if self.started:
            host, port = self.servers[0].sockets[0].getsockname()[:2]
            log.info("serving on http://%s:%d", host, port)

    def handle_exit(self, sig, frame) -> None:
        if not self.should_exit:
            self.in_flight_at_stop = self.service.traffic.in_flight
            log.info("signal %d: draining %d request(s) in flight", sig, self.in_flight_at_stop)
            self.service.drain()
        super().handle_exit(sig, frame)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m slapjax.export.serve",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--export", required=True, help="export folder (python -m slapjax export)")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8080, help="0: any free port (logged)")
    parser.add_argument(
        "--backend",
        default="torch",
        choices=BACKENDS,
        help="torch (the default) or onnxruntime (an export made with --format onnx or both)",
    )
    parser.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:1, ...")
    parser.add_argument("--max-batch", type=int, default=32, help="images per forward pass")
    parser.add_argument("--max-wait-ms", type=float, default=5.0, help="longest wait for a batch")
    parser.add_argument("--max-queue", type=int, default=1024, help="jobs waiting, then 503")
    parser.add_argument("--text-cache", type=int, default=4096, help="task embeddings kept")
    parser.add_argument(
        "--threads", type=int, default=0, help="torch (onnxruntime) CPU threads (0: default)"
    )
    parser.add_argument("--graceful-timeout-s", type=int, default=30)
    parser.add_argument("--log-level", default="info")
    parser.add_argument("--access-log", action="store_true", help="log every request")
    parser.add_argument(
        "--header-timeout-s", type=float, default=10.0,
        help="a request's head must arrive within this (then 408 and close); %(default)s",
    )  # fmt: skip
    parser.add_argument(
        "--keep-alive-s", type=int, default=5,
        help="an idle keep-alive connection is closed after this; %(default)s",
    )  # fmt: skip
    parser.add_argument(
        "--max-requests-per-connection", type=int, default=1000,
        help="the answer to the Nth request on one connection closes it; %(default)s",
    )  # fmt: skip
    for f in dataclasses.fields(Limits):
        flag = f"--{f.name.replace('_', '-')}"
        parser.add_argument(flag, type=type(f.default), default=f.default, help="%(default)s")
    return parser


def options_from_args(args: argparse.Namespace) -> Options:
    limits = Limits(**{f.name: getattr(args, f.name) for f in dataclasses.fields(Limits)})
    return Options(
        export=args.export,
        backend=args.backend,
        device=args.device,
        max_batch=args.max_batch,
        max_wait_ms=args.max_wait_ms,
        max_queue=args.max_queue,
        text_cache=args.text_cache,
        threads=args.threads,
        limits=limits,
    )


def make_server(args: argparse.Namespace) -> Server:
    """The app, its service and the uvicorn server, with the flags' connection limits."""
    asgi_app, service = create_app(options_from_args(args))
    protocol = connection_class(
        header_timeout_s=args.header_timeout_s,
        body_timeout_s=args.body_timeout_s,
        max_requests=args.max_requests_per_connection,
        on_timeout=service.metrics.timeouts,
    )
    config = uvicorn.Config(
        asgi_app,
        host=args.host,
        port=args.port,
        http=protocol,
        log_level=args.log_level,
        access_log=args.access_log,
        timeout_keep_alive=args.keep_alive_s,
        timeout_graceful_shutdown=args.graceful_timeout_s,
    )
    return Server(config, service)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("max_batch", "max_queue", "text_cache", "max_requests_per_connection",
                 "max_json_depth", "keep_alive_s"):  # fmt: skip
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.max_wait_ms < 0 or args.threads < 0:
        parser.error("--max-wait-ms and --threads must be >= 0")
    for name in ("header_timeout_s", "body_timeout_s"):
        if not getattr(args, name) > 0:
            parser.error(f"--{name.replace('_', '-')} must be > 0")
    if not Path(args.export).is_dir():
        print(f"error: {args.export}: export folder does not exist", file=sys.stderr)
        return 2
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    server = make_server(args)
    service = server.service

    # uvicorn raises the signal it stopped on again once it has shut down; with these handlers
    # in place that stops nothing more, and the process exits with its own code. (One that
    # comes before uvicorn takes the signals over stops the server as soon as it starts.)
    def stop(sig, frame):
        server.should_exit = True

    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        server.run()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    traffic = service.traffic
    signalled = server.in_flight_at_stop
    log.info(
        "stopped: %d prediction request(s) accepted, %d answered%s, %d client(s) hung up",
        traffic.accepted, traffic.answered,
        "" if signalled is None else f" ({signalled} in flight at the signal)",
        traffic.disconnected,
    )  # fmt: skip
    return server.exit_code


if __name__ == "__main__":
    sys.exit(main())
