"""Load test of the reference service: throughput and latency, with batching on and off.

    python -m benchmarks.serve_load --export runs/synthetic/export
        [--concurrency 1 8 32] [--requests 1000] [--seconds 10] [--rounds 3] [--tasks 4]
        [--threads 1] [--backend torch|onnxruntime] [--out runs/serve_load]

Needs an export. The synthetic one: `make demo` (trains the synthetic recipe into
runs/synthetic), then `make export EXP=synthetic` (writes runs/synthetic/export).

What it does, all on this machine: starts `python -m slapjax.export.serve` twice on free
127.0.0.1 ports, with `--max-batch 32` (batching on) and `--max-batch 1` (off), and waits for
their `/healthz`. Then, `--rounds` times: times a direct `SlapPredictor.predict` call (one
image, the same tasks) as the reference, and for each concurrency and server sends JSON
requests (a PNG at the model's size, base64, and `--tasks` task strings) over that many
keep-alive connections from this process, each waiting for its answer before sending the
next, until `--requests` are answered or `--seconds` pass. Load on this shared machine comes
in bursts that only add time, so each setting keeps its best round (the highest throughput;
for the direct call, the lowest mean time). Last, SIGTERM to both.

`python -m benchmarks.backends` runs the same clients against the torch and the onnxruntime
backends of the service in one run (`ServerProcess(..., backend=)`).

Throughput is answered requests per second of wall time; latency is per request, as the
client sees it. The servers and this client share the machine's cores (a robot's clients
would not), so the figures to compare are the ratios measured in one run. Prints a table and
the two ratios the service is held to, and writes them as markdown and JSON under `--out`.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import io
import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import tempfile
import time

import httpx
import numpy as np
from PIL import Image

from benchmarks import common

REPO = pathlib.Path(__file__).resolve().parents[1]
TASKS = [
    "turn on the stove", "wash the dishes", "open the fridge", "cut the bread",
    "put the pan on the stove", "throw away the rubbish", "get a plate", "wipe the counter",
    "fill the kettle", "take out the milk", "rinse the knife", "put the eggs in the pan",
]  # fmt: skip
BATCHING = {"on": 32, "off": 1}


def percentile(values, q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if len(values) else float("nan")


def make_images(size: int, count: int, seed: int = 0) -> list[bytes]:
    """`count` distinct PNG files of `size` x `size` (smooth gradients plus noise)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        ramp = np.linspace(0, 255, size)[None, :, None] * rng.random(3)
        noise = rng.normal(0, 30, (size, size, 3))
        array = np.clip(ramp + noise, 0, 255).astype(np.uint8)
        buffer = io.BytesIO()
        Image.fromarray(array).save(buffer, format="PNG")
        out.append(buffer.getvalue())
    return out


# =============================================================================
# The reference: a direct predictor call
# =============================================================================


def direct_predictor(
    export: str, image: bytes, tasks: list[str], threads: int, backend: str = "torch"
):
    """A function timing `repeats` direct `predict(image, tasks)` calls of the backend's
    predictor (`SlapPredictor`, or `OnnxPredictor` for onnxruntime)."""
    if backend == "onnxruntime":
        from slapjax.export.onnx_predictor import OnnxPredictor

        predictor = OnnxPredictor.from_export(export, threads=threads)
    else:
        import torch

        from slapjax.export.torch_predictor import SlapPredictor

        if threads:
            torch.set_num_threads(threads)
        predictor = SlapPredictor.from_export(export)
    with Image.open(io.BytesIO(image)) as decoded:
        array = np.asarray(decoded.convert("RGB"))
    for _ in range(10):  # warm-up
        predictor.predict(array, tasks)

    def timed(repeats: int) -> list[float]:
        return common.wall_times(lambda: predictor.predict(array, tasks), repeats)

    return timed


# =============================================================================
# The server and the clients
# =============================================================================


class ServerProcess:
    """`python -m slapjax.export.serve` on a free 127.0.0.1 port, stopped with SIGTERM."""

    def __init__(
        self,
        export: str,
        max_batch: int,
        max_wait_ms: float,
        threads: int,
        log_dir,
        backend: str = "torch",
    ):
        self.log_path = pathlib.Path(log_dir) / f"serve_{backend}_max_batch_{max_batch}.log"
        self.log = open(self.log_path, "w")
        command = [
            sys.executable, "-m", "slapjax.export.serve", "--export", export, "--port", "0",
            "--max-batch", str(max_batch), "--max-wait-ms", str(max_wait_ms),
            "--threads", str(threads), "--backend", backend,
        ]  # fmt: skip
        self.process = subprocess.Popen(
            command, cwd=REPO, stdout=self.log, stderr=subprocess.STDOUT, env=os.environ.copy()
        )
        self.url = self._wait_ready(timeout=180)

    def _wait_ready(self, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        url = None
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"the server exited: {self.log_path.read_text()[-2000:]}")
            if url is None:
                found = re.search(r"serving on (http://\S+)", self.log_path.read_text())
                url = found and found.group(1)
            if url is not None:
                try:
                    if httpx.get(f"{url}/healthz", timeout=5).status_code == 200:
                        return url
                except httpx.TransportError:
                    pass
            time.sleep(0.1)
        self.stop()
        raise TimeoutError(f"the server was not ready in {timeout} s: {self.log_path}")

    def stop(self) -> int:
        self.process.send_signal(signal.SIGTERM)
        try:
            code = self.process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.process.kill()
            code = self.process.wait()
        self.log.close()
        return code


class Connection:
    """One keep-alive HTTP/1.1 connection sending pre-encoded requests.

    The timed clients are this rather than httpx: httpx spends several milliseconds of CPU per
    request here, more than the server, and the two share the cores. httpx still does the
    health checks and the check of one whole answer.
    """

    def __init__(self, url: str):
        self.host, self.port = url.removeprefix("http://").split(":")
        self.reader = self.writer = None

    async def post(self, request: bytes) -> tuple[int, bytes]:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, int(self.port))
        self.writer.write(request)
        head = await self.reader.readuntil(b"\r\n\r\n")
        status = int(head[9:12])
        length = re.search(rb"(?i)\r\ncontent-length: *(\d+)", head)
        body = await self.reader.readexactly(int(length.group(1)))
        if re.search(rb"(?i)\r\nconnection: *close", head):
            self.close()
        return status, body

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.reader = self.writer = None


def encode_requests(url: str, bodies: list[bytes]) -> list[bytes]:
    host = url.removeprefix("http://")
    return [
        f"POST /v1/predict HTTP/1.1\r\nhost: {host}\r\ncontent-type: application/json\r\n"
        f"content-length: {len(body)}\r\n\r\n".encode()
        + body
        for body in bodies
    ]


async def load(url: str, bodies: list[bytes], concurrency: int, requests: int, seconds: float):
    """`concurrency` clients in a closed loop; per-request latencies and the wall time."""
    encoded = encode_requests(url, bodies)
    connections = [Connection(url) for _ in range(concurrency)]
    latencies, errors, sent = [], [], 0

    async def one(connection: Connection, i: int) -> float:
        start = time.perf_counter()
        status, body = await connection.post(encoded[i % len(encoded)])
        if status != 200 or b'"regions"' not in body:
            raise RuntimeError(f"{status}: {body[:200]!r}")
        return time.perf_counter() - start

    async def worker(w: int):
        nonlocal sent
        while sent < requests and time.perf_counter() < deadline:
            sent += 1
            try:
                latencies.append(await one(connections[w], sent + w))
            except Exception as e:  # counted; the connection is opened again
                errors.append(repr(e))
                connections[w].close()

    # Warm-up: every connection opened and used once, not timed.
    await asyncio.gather(*(one(c, w) for w, c in enumerate(connections)))
    start = time.perf_counter()
    deadline = start + seconds
    await asyncio.gather(*(worker(w) for w in range(concurrency)))
    wall = time.perf_counter() - start
    for connection in connections:
        connection.close()
    return latencies, errors, wall


def check_answer(url: str, body: bytes, tasks: list[str]) -> None:
    """One answer read whole with httpx: a region per task, in order."""
    response = httpx.post(f"{url}/v1/predict", content=body,
                          headers={"content-type": "application/json"}, timeout=60)  # fmt: skip
    response.raise_for_status()
    assert [r["task"] for r in response.json()["regions"]] == tasks, response.text[:300]


def summary(latencies, errors, wall) -> dict:
    return {
        "requests": len(latencies),
        "errors": len(errors),
        "first_error": errors[0] if errors else None,
        "seconds": wall,
        "throughput_rps": len(latencies) / wall,
        "p50_ms": percentile(latencies, 50) * 1e3,
        "p99_ms": percentile(latencies, 99) * 1e3,
    }


def batches(url: str) -> tuple[float, float]:
    """The server's forward passes and the images they held so far (from /metrics)."""
    text = httpx.get(f"{url}/metrics", timeout=10).text
    count = re.search(r"^slap_batch_size_count (\S+)", text, re.M)
    total = re.search(r"^slap_batch_size_sum (\S+)", text, re.M)
    return float(count.group(1)), float(total.group(1))


# =============================================================================
# Report
# =============================================================================


def markdown(result: dict) -> str:
    load = f"{result['loadavg_before'][0]}, {result['loadavg_after'][0]}"
    m = result["machine"]
    lines = [
        f"Export `{result['export']}` ({result['image_size']} px, {result['tasks_per_request']} "
        f"tasks a request), {m['cores']} CPU cores ({m['cpu']}), "
        f"{result.get('backend', 'torch')} threads {result['threads']}, "
        f"--max-wait-ms {result['max_wait_ms']:g}; best of {result['rounds']} rounds; "
        f"load average before, after: {load}.",
        "",
        "| batching | concurrency | requests | throughput (req/s) | p50 (ms) | p99 (ms) | "
        "mean batch |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for row in result["rows"]:
        lines.append(
            f"| {row['batching']} (max-batch {row['max_batch']}) | {row['concurrency']} | "
            f"{row['requests']} | {row['throughput_rps']:.1f} | {row['p50_ms']:.2f} | "
            f"{row['p99_ms']:.2f} | {row['mean_batch']:.1f} |"
        )
    direct = result["direct"]
    lines += [
        f"| direct `predict` ({result.get('backend', 'torch')}) | - | {direct['calls']} | - | "
        f"{direct['p50_ms']:.2f} | {direct['p99_ms']:.2f} | 1 |",
        "",
    ]
    ratios = result["ratios"]
    lines.append(
        f"Throughput at concurrency {ratios['concurrency']}, batching on / off: "
        f"**{ratios['throughput_on_over_off']:.2f}x**. p99 at concurrency 1 (batching on) / "
        f"p99 of the direct call: **{ratios['p99_c1_over_direct']:.2f}x** "
        f"(p50 {ratios['p50_c1_over_direct']:.2f}x)."
    )
    return "\n".join(lines) + "\n"


# What `main` takes by default: the settings of the figures in BENCHMARKS.md.
DEFAULTS = dict(
    concurrency=[1, 8, 32], requests=1000, seconds=10.0, rounds=3, tasks=4, images=16,
    threads=1, max_wait_ms=5.0, direct_calls=200, backend="torch",
)  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    d = DEFAULTS
    parser.add_argument("--export", required=True, help="export folder (see above)")
    parser.add_argument("--concurrency", type=int, nargs="+", default=d["concurrency"])
    parser.add_argument("--requests", type=int, default=d["requests"], help="per run, at most")
    parser.add_argument("--seconds", type=float, default=d["seconds"], help="per run, at most")
    parser.add_argument("--rounds", type=int, default=d["rounds"], help="runs of each; best kept")
    parser.add_argument("--tasks", type=int, default=d["tasks"], help="task strings per request")
    parser.add_argument("--images", type=int, default=d["images"], help="distinct images sent")
    parser.add_argument("--threads", type=int, default=d["threads"], help="intra-op threads")
    parser.add_argument(
        "--backend", default=d["backend"], choices=("torch", "onnxruntime"),
        help="the servers' and the direct call's backend (onnxruntime: --format onnx|both)",
    )  # fmt: skip
    parser.add_argument("--max-wait-ms", type=float, default=d["max_wait_ms"])
    parser.add_argument("--direct-calls", type=int, default=d["direct_calls"], help="per round")
    common.add_output_args(parser, out="runs/serve_load")
    args = parser.parse_args(argv)
    export = pathlib.Path(args.export)
    if not (export / "manifest.json").is_file():
        print(
            f"error: {export}: no export there. Make the synthetic one with `make demo`, then "
            "`make export EXP=synthetic` (runs/synthetic/export).",
            file=sys.stderr,
        )
        return 2
    options = {k: getattr(args, k) for k in DEFAULTS}
    result = run(str(export), **options)
    table = markdown(result)
    print()
    print(table)
    common.finish(args, "serve_load", result, table)
    return 0


def run(export: str, **options) -> dict:
    """The load test of `export` (options: `DEFAULTS`' names); the result `markdown` shows."""
    unknown = sorted(set(options) - set(DEFAULTS))
    if unknown:
        raise TypeError(f"unknown serve_load options {unknown}; known: {sorted(DEFAULTS)}")
    args = argparse.Namespace(**{**DEFAULTS, **options})
    export = pathlib.Path(export)
    size = json.loads((export / "preprocess.json").read_text())["image_size"]
    images = make_images(size, args.images)
    rng = np.random.default_rng(1)
    task_lists = [list(rng.choice(TASKS, args.tasks, replace=False)) for _ in images]
    bodies = [
        json.dumps({"image": base64.b64encode(img).decode(), "tasks": tasks}).encode()
        for img, tasks in zip(images, task_lists, strict=True)
    ]
    load_before = common.loadavg()
    direct_timed = direct_predictor(
        str(export), images[0], task_lists[0], args.threads, args.backend
    )

    # Both servers run for the whole test (an idle one costs nothing); every round times the
    # direct call and each setting once, so bursts of load on the shared machine hit all of
    # them alike. Such bursts only ever add time: each setting keeps its best round.
    best: dict[tuple, dict] = {}
    with tempfile.TemporaryDirectory() as logs:
        servers = {}
        try:
            for batching, max_batch in BATCHING.items():
                servers[batching] = ServerProcess(
                    str(export), max_batch, args.max_wait_ms, args.threads, logs, args.backend
                )
                check_answer(servers[batching].url, bodies[0], task_lists[0])
            for round_ in range(args.rounds):
                times = direct_timed(args.direct_calls)
                direct = {
                    "calls": len(times),
                    "mean_ms": float(np.mean(times)) * 1e3,
                    "p50_ms": percentile(times, 50) * 1e3,
                    "p99_ms": percentile(times, 99) * 1e3,
                }
                print(f"round {round_ + 1}: direct predict p50 {direct['p50_ms']:.2f} ms, "
                      f"p99 {direct['p99_ms']:.2f} ms")  # fmt: skip
                if "direct" not in best or direct["mean_ms"] < best["direct"]["mean_ms"]:
                    best["direct"] = direct
                for concurrency in args.concurrency:
                    for batching, server in servers.items():
                        row = run_setting(server, bodies, batching, concurrency, args)
                        key = (batching, concurrency)
                        if key not in best or row["throughput_rps"] > best[key]["throughput_rps"]:
                            best[key] = row
        finally:
            codes = {name: server.stop() for name, server in servers.items()}
    if any(codes.values()):
        print(f"warning: server exit codes {codes}", file=sys.stderr)

    rows = [best[(b, c)] for b in BATCHING for c in args.concurrency]
    direct = best["direct"]
    top, low = max(args.concurrency), min(args.concurrency)
    ratios = {
        "concurrency": top,
        "throughput_on_over_off": best[("on", top)]["throughput_rps"]
        / best[("off", top)]["throughput_rps"],
        "p99_c1_over_direct": best[("on", low)]["p99_ms"] / direct["p99_ms"],
        "p50_c1_over_direct": best[("on", low)]["p50_ms"] / direct["p50_ms"],
    }
    result = {
        "export": str(export),
        "image_size": size,
        "tasks_per_request": args.tasks,
        "threads": args.threads,
        "backend": args.backend,
        "max_wait_ms": args.max_wait_ms,
        "rounds": args.rounds,
        "machine": common.machine(),
        "loadavg_before": load_before,
        "loadavg_after": common.loadavg(),
        "direct": direct,
        "rows": rows,
        "ratios": ratios,
    }
    return result


def figures(result: dict) -> dict:
    return {k: v for k, v in result["ratios"].items() if k != "concurrency"}


def run_setting(server: ServerProcess, bodies, batching: str, concurrency: int, args) -> dict:
    """One bounded run against one server; its row of the table."""
    count, images_in = batches(server.url)
    latencies, errors, wall = asyncio.run(
        load(server.url, bodies, concurrency, args.requests, args.seconds)
    )
    count_after, images_after = batches(server.url)
    row = dict(batching=batching, max_batch=BATCHING[batching], concurrency=concurrency)
    mean_batch = (images_after - images_in) / max(count_after - count, 1.0)
    row.update(summary(latencies, errors, wall), mean_batch=mean_batch)
    print(
        f"  batching {batching:3s} c={concurrency:3d}: {row['requests']} requests in {wall:.1f} s, "
        f"{row['throughput_rps']:.1f} req/s, p50 {row['p50_ms']:.2f} ms, p99 "
        f"{row['p99_ms']:.2f} ms, mean batch {mean_batch:.1f}, errors {len(errors)}"
    )
    return row


if __name__ == "__main__":
    sys.exit(main())
