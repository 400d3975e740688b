"""What the service says about itself: Prometheus metrics and the accepted/answered counts.

`GET /metrics` serves, in Prometheus' text format (one registry per app, so two apps in one
process do not share counts):

    slap_requests_total{endpoint, status}   HTTP requests answered; status="disconnected"
                                            for a client that hung up before its answer
    slap_connection_timeouts_total{phase}   connections closed by a timeout: "head" (the
                                            request's head not complete in time) or "body"
                                            (its body not complete, the backstop of the
                                            app's 408; connections.py)
    slap_request_seconds{endpoint}          latency histogram, request start to last byte
    slap_in_flight_requests                 requests being handled now
    slap_batch_size                         images per forward pass (histogram)
    slap_forward_seconds                    time of each forward pass (histogram)
    slap_queue_depth                        jobs waiting for a batch
    slap_text_cache_hits_total, slap_text_cache_misses_total, slap_text_cache_entries
    slap_ready                              1 once the model is loaded and warmed up
    slap_backend_info{backend, device}      1: the predictor's backend (torch, onnxruntime)

`MetricsMiddleware` measures every HTTP request (the endpoint label is the route, or
"other", so a client cannot grow the label set) and counts the predictions accepted,
answered and disconnected, which the server logs when it stops. A disconnect (the server
told the app `http.disconnect` before the answer was complete, e.g. a client gone mid-body,
or the connection marked the request's scope, e.g. a client gone while its batch ran) is
logged in one line and counted as status="disconnected", never as a 500: an error-rate
alert on 5xx pages for the service's faults only.
"""

from __future__ import annotations

import logging
import time

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    Info,
    generate_latest,
)

ENDPOINTS = ("/v1/predict", "/v1/task-obstacle", "/healthz", "/metrics")
PREDICTIONS = ("/v1/predict", "/v1/task-obstacle")
LATENCY_BUCKETS = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)
DISCONNECTED = "disconnected"  # the status label of a request whose client hung up
HUNG_UP = "slap.hung_up"  # the scope key connections.py sets when a client hangs up

log = logging.getLogger("slapjax.serve")


class Metrics:
    """The registry and its series (names above)."""

    def __init__(self):
        self.registry = registry = CollectorRegistry()
        self.requests = Counter(
            "slap_requests", "HTTP requests answered", ["endpoint", "status"], registry=registry
        )
        self.latency = Histogram(
            "slap_request_seconds",
            "HTTP request latency, from the request to the last byte of the answer",
            ["endpoint"],
            buckets=LATENCY_BUCKETS,
            registry=registry,
        )
        self.in_flight = Gauge(
            "slap_in_flight_requests", "requests being handled", registry=registry
        )
        self.batch_size = Histogram(
            "slap_batch_size", "images per forward pass", buckets=BATCH_BUCKETS, registry=registry
        )
        self.forward = Histogram(
            "slap_forward_seconds",
            "time of one batched forward pass",
            buckets=LATENCY_BUCKETS,
            registry=registry,
        )
        self.queue_depth = Gauge("slap_queue_depth", "jobs waiting for a batch", registry=registry)
        self.cache_hits = Counter(
            "slap_text_cache_hits", "task strings found in the text cache", registry=registry
        )
        self.cache_misses = Counter(
            "slap_text_cache_misses", "task strings run through the text tower", registry=registry
        )
        self.cache_entries = Gauge(
            "slap_text_cache_entries", "task embeddings in the cache", registry=registry
        )
        self.timeouts = Counter(
            "slap_connection_timeouts",
            "connections closed because a request's head or body did not arrive in time",
            ["phase"],
            registry=registry,
        )
        self.ready = Gauge(
            "slap_ready", "1 once the model is loaded and warmed up", registry=registry
        )
        self.backend = Info(
            "slap_backend", "the predictor's backend (torch or onnxruntime)", registry=registry
        )

    def render(self) -> tuple[bytes, str]:
        """The text exposition and its content type."""
        return generate_latest(self.registry), CONTENT_TYPE_LATEST


class MetricsMiddleware:
    """ASGI middleware: latency and status of every request; accepted/answered predictions."""

    def __init__(self, app, metrics: Metrics):
        self.app = app
        self.metrics = metrics
        self.accepted = 0  # prediction requests that reached the app (whatever the answer)
        self.answered = 0  # ... whose answer was handed, whole, to the server
        self.disconnected = 0  # ... whose client hung up first
        self.in_flight = 0

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        path = scope["path"]
        endpoint = path if path in ENDPOINTS else "other"
        prediction = endpoint in PREDICTIONS
        status = 500  # if the app fails before it answers
        finished = disconnected = False
        received = 0

        async def receive_and_watch():
            nonlocal disconnected, received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
            elif message["type"] == "http.disconnect" and not finished:
                disconnected = True
            return message

        async def send_and_watch(message):
            nonlocal status, finished
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)
            if message["type"] == "http.response.body" and not message.get("more_body", False):
                finished = True

        start = time.perf_counter()
        self.in_flight += 1
        self.metrics.in_flight.inc()
        self.accepted += prediction
        try:
            await self.app(scope, receive_and_watch, send_and_watch)
        finally:
            self.in_flight -= 1
            self.metrics.in_flight.dec()
            disconnected = disconnected or scope.get(HUNG_UP, False)
            if disconnected:
                self.disconnected += prediction
                declared = dict(scope["headers"]).get(b"content-length", b"?").decode("latin-1")
                host, port = scope.get("client") or ("?", "?")
                log.info(
                    "client %s:%s hung up before its answer: %s %s, %d of %s body bytes received",
                    host, port, scope["method"], path, received, declared,
                )  # fmt: skip
            else:
                self.answered += prediction and finished
            label = DISCONNECTED if disconnected else str(status)
            self.metrics.requests.labels(endpoint, label).inc()
            self.metrics.latency.labels(endpoint).observe(time.perf_counter() - start)
