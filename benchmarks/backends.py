"""torch against onnxruntime, in one run: the predictor alone and the service under load.

    python -m benchmarks.backends --export runs/synthetic/export    # --format onnx or both
        [--calls 200] [--concurrency 1 32] [--requests 1000] [--seconds 10] [--rounds 3]
        [--tasks 4] [--threads 1] [--out runs/backends]

Needs an export with both formats: `python -m slapjax export --exp synthetic --format both`
(the torch predictor reads its torch folder, the onnx predictor its onnx/ graphs).

What it measures, on this machine, each backend with the same `--threads` intra-op threads:

* the predictor: `SlapPredictor.predict` and `OnnxPredictor.predict` on one image (at the
  model's size) and `--tasks` task strings (their embeddings cached, the steady state of a
  robot asking the same tasks), `--calls` calls each, timed round-robin (load drifts hit both
  alike): p50 and p99 latency;
* the service: `python -m slapjax.export.serve --backend torch` and `--backend onnxruntime`
  (`--max-batch 32`), the closed-loop JSON clients of `benchmarks.serve_load` at each
  `--concurrency`: throughput (answered requests per second) and p50/p99 latency.

Every figure is also given as a ratio to torch's in the same round; `--rounds` times, each
setting keeping its best round (the lowest p50, the highest throughput: load on a shared
machine only adds time). The issue's goals: onnxruntime's single-image p50 at most 0.7x
torch's, and its throughput at concurrency 32 at least torch's.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import pathlib
import sys
import tempfile

import numpy as np
from PIL import Image

from benchmarks import common, serve_load

BACKENDS = ("torch", "onnxruntime")
DEFAULTS = dict(
    calls=200, concurrency=[1, 32], requests=1000, seconds=10.0, rounds=3, tasks=4, images=16,
    threads=1, max_wait_ms=5.0,
)  # fmt: skip


def predictors(export: str, threads: int) -> dict:
    """{backend: predictor} of the export, each limited to `threads` intra-op threads."""
    import torch

    from slapjax.export.onnx_predictor import OnnxPredictor
    from slapjax.export.torch_predictor import SlapPredictor

    torch.set_num_threads(threads)
    return {
        "torch": SlapPredictor.from_export(export),
        "onnxruntime": OnnxPredictor.from_export(export, threads=threads),
    }


def time_predictors(found: dict, array: np.ndarray, tasks: list[str], calls: int) -> dict:
    """p50/p99 ms of `predict(array, tasks)` per backend, round-robin after a warm-up."""
    fns = {name: (lambda p=p: p.predict(array, tasks)) for name, p in found.items()}
    wall, _ = common.interleaved(fns, calls, warmup=10)
    return {
        name: {
            "calls": len(times),
            "p50_ms": serve_load.percentile(times, 50) * 1e3,
            "p99_ms": serve_load.percentile(times, 99) * 1e3,
        }
        for name, times in wall.items()
    }


def run(export: str, **options) -> dict:
    """The comparison on `export` (options: `DEFAULTS`' names); the result `markdown` shows."""
    unknown = sorted(set(options) - set(DEFAULTS))
    if unknown:
        raise TypeError(f"unknown backends options {unknown}; known: {sorted(DEFAULTS)}")
    args = argparse.Namespace(**{**DEFAULTS, **options})
    export_dir = pathlib.Path(export)
    manifest = json.loads((export_dir / "manifest.json").read_text())
    if manifest.get("formats") != ["torch", "onnx"]:
        formats = manifest.get("formats", ["torch"])
        raise ValueError(f"{export}: not a --format both export (it holds {formats})")
    size = json.loads((export_dir / "preprocess.json").read_text())["image_size"]
    images = serve_load.make_images(size, args.images)
    rng = np.random.default_rng(1)
    task_lists = [list(rng.choice(serve_load.TASKS, args.tasks, replace=False)) for _ in images]
    bodies = [
        json.dumps({"image": base64.b64encode(img).decode(), "tasks": tasks}).encode()
        for img, tasks in zip(images, task_lists, strict=True)
    ]
    with Image.open(io.BytesIO(images[0])) as decoded:
        array = np.asarray(decoded.convert("RGB"))
    load_before = common.loadavg()
    found = predictors(export, args.threads)
    # The predictors' answers agree (a benchmark of a wrong answer would be no figure).
    means = {k: np.asarray(p.predict(array, task_lists[0])[0]) for k, p in found.items()}
    agreement = float(np.abs(means["torch"] - means["onnxruntime"]).max())

    best_direct: dict[str, dict] = {}
    best_rows: dict[tuple, dict] = {}
    with tempfile.TemporaryDirectory() as logs:
        servers = {}
        try:
            for backend in BACKENDS:
                servers[backend] = serve_load.ServerProcess(
                    export, 32, args.max_wait_ms, args.threads, logs, backend=backend
                )
                serve_load.check_answer(servers[backend].url, bodies[0], task_lists[0])
            for round_ in range(args.rounds):
                direct = time_predictors(found, array, task_lists[0], args.calls)
                print(f"round {round_ + 1}: predict p50 " + ", ".join(
                    f"{k} {v['p50_ms']:.2f} ms" for k, v in direct.items()))  # fmt: skip
                for backend, row in direct.items():
                    if backend not in best_direct or row["p50_ms"] < best_direct[backend]["p50_ms"]:
                        best_direct[backend] = row
                for concurrency in args.concurrency:
                    for backend, server in servers.items():
                        row = serve_load.run_setting(server, bodies, "on", concurrency, args)
                        row.update(backend=backend)
                        key = (backend, concurrency)
                        if key not in best_rows or (
                            row["throughput_rps"] > best_rows[key]["throughput_rps"]
                        ):
                            best_rows[key] = row
        finally:
            codes = {name: server.stop() for name, server in servers.items()}
    if any(codes.values()):
        print(f"warning: server exit codes {codes}", file=sys.stderr)

    torch_direct = best_direct["torch"]
    ratios = {
        "predict_p50_onnx_over_torch": best_direct["onnxruntime"]["p50_ms"]
        / torch_direct["p50_ms"],
        "predict_p99_onnx_over_torch": best_direct["onnxruntime"]["p99_ms"]
        / torch_direct["p99_ms"],
    }
    for c in args.concurrency:
        onnx_row, torch_row = best_rows[("onnxruntime", c)], best_rows[("torch", c)]
        ratios[f"throughput_c{c}_onnx_over_torch"] = (
            onnx_row["throughput_rps"] / torch_row["throughput_rps"]
        )
        ratios[f"p50_c{c}_onnx_over_torch"] = onnx_row["p50_ms"] / torch_row["p50_ms"]
        ratios[f"p99_c{c}_onnx_over_torch"] = onnx_row["p99_ms"] / torch_row["p99_ms"]
    return {
        "export": str(export),
        "image_size": size,
        "tasks_per_request": args.tasks,
        "threads": args.threads,
        "rounds": args.rounds,
        "max_wait_ms": args.max_wait_ms,
        "machine": common.machine(),
        "loadavg_before": load_before,
        "loadavg_after": common.loadavg(),
        "max_abs_mean_diff_m": agreement,
        "direct": best_direct,
        "rows": [best_rows[(b, c)] for c in args.concurrency for b in BACKENDS],
        "ratios": ratios,
    }


def figures(result: dict) -> dict:
    return dict(result["ratios"])


def markdown(result: dict) -> str:
    m = result["machine"]
    load = f"{result['loadavg_before'][0]}, {result['loadavg_after'][0]}"
    lines = [
        f"Export `{result['export']}` ({result['image_size']} px, "
        f"{result['tasks_per_request']} tasks a request), {m['cores']} CPU cores ({m['cpu']}), "
        f"{result['threads']} intra-op thread(s) for each backend; best of {result['rounds']} "
        f"rounds; load average before, after: {load}. The two predictors' means differ by at "
        f"most {result['max_abs_mean_diff_m']:.2g} m.",
        "",
        "| backend | predict p50 (ms) | predict p99 (ms) |",
        "| --- | ---: | ---: |",
    ]
    for backend, row in result["direct"].items():
        lines.append(f"| {backend} | {row['p50_ms']:.2f} | {row['p99_ms']:.2f} |")
    lines += [
        "",
        "| service, backend | concurrency | requests | throughput (req/s) | p50 (ms) | p99 (ms) "
        "| mean batch |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for row in result["rows"]:
        lines.append(
            f"| {row['backend']} | {row['concurrency']} | {row['requests']} | "
            f"{row['throughput_rps']:.1f} | {row['p50_ms']:.2f} | {row['p99_ms']:.2f} | "
            f"{row['mean_batch']:.1f} |"
        )
    r = result["ratios"]
    lines += ["", "onnxruntime / torch, same run:", ""]
    lines += [f"- {k}: **{v:.2f}x**" for k, v in r.items()]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    d = DEFAULTS
    parser.add_argument("--export", required=True, help="an export made with --format both")
    parser.add_argument("--calls", type=int, default=d["calls"], help="predict calls a round")
    parser.add_argument("--concurrency", type=int, nargs="+", default=d["concurrency"])
    parser.add_argument("--requests", type=int, default=d["requests"], help="per run, at most")
    parser.add_argument("--seconds", type=float, default=d["seconds"], help="per run, at most")
    parser.add_argument("--rounds", type=int, default=d["rounds"], help="best of; see above")
    parser.add_argument("--tasks", type=int, default=d["tasks"], help="task strings a request")
    parser.add_argument("--images", type=int, default=d["images"], help="distinct images sent")
    parser.add_argument("--threads", type=int, default=d["threads"], help="intra-op threads")
    parser.add_argument("--max-wait-ms", type=float, default=d["max_wait_ms"])
    common.add_output_args(parser, out="runs/backends")
    args = parser.parse_args(argv)
    try:
        result = run(args.export, **{k: getattr(args, k) for k in DEFAULTS})
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    table = markdown(result)
    print()
    print(table)
    common.finish(args, "backends", result, table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
