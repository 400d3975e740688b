"""Examples per second from the TFDS data source through grain batching, against workers.

    .venv/bin/python -m benchmarks.input_pipeline [--data TFDS_DIR] [--workers 0 1 2 CORES]
        [--buffer 2] [--read-threads 8] [--repeats 1] [--small] [--out runs/benchmarks]

Without --data it generates prepared scenes (noisy 224x224 JPEGs, so decoding
costs what a real image costs) and builds a dataset in a temporary folder.
Prints one row per stage: the bare data source (read + JPEG decode, one
thread) and the training loader at each worker_count (read, decode, convert,
batch), with `--buffer` batches prefetched per worker and `--read-threads`
reading threads in each process that reads. The first batch of a loader (worker
start-up) is timed separately; each rate is the best of `--repeats`, and its
ratio to the first worker_count (0) is measured in the same run. The main process's CPU time
per example shows where the work runs: the data source decodes each JPEG where
it is read, so with workers the decode is in them and the main process only
receives batches. `--small` is a quick run. Writes input_pipeline.json and
input_pipeline.md under `--out`.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))

from data_pipeline import builder  # noqa: E402
from slapjax import input_pipeline as ip  # noqa: E402


def generate(root: pathlib.Path, *, takes: int, frames: int, tasks: int, image_size: int):
    import scene_fixture  # the tests' writer of prepared scenes

    spec = [(f"bench_k{t % 2}_{t}", f"bench/{t % 2}", frames, tasks) for t in range(takes)]
    scene_fixture.write_scenes(root / "data", spec, image_size=image_size, noise=40.0)
    return builder.build(root / "data", root / "tfds")


def time_source(data_dir, n: int) -> float:
    source = ip.data_source(data_dir)
    n = min(n, len(source))
    start = time.perf_counter()
    for i in range(n):
        source[i]
    return n / (time.perf_counter() - start)


def time_loader(
    data_dir,
    *,
    batch_size: int,
    batches: int,
    workers: int,
    buffer: int = 2,
    read_threads: int = 8,
    stats: dict | None = None,
):
    """(first batch s, examples/s of the next `batches`); `stats` gets the main CPU ms/example."""
    loader = ip.make_train_loader(
        data_dir,
        batch_size=batch_size,
        seed=0,
        heldout=None,
        worker_count=workers,
        worker_buffer_size=buffer,
        read_threads=read_threads,
        process_index=0,
        process_count=1,
    )
    it = iter(loader)
    start = time.perf_counter()
    next(it)
    first = time.perf_counter() - start
    cpu = time.process_time()  # this process, every thread of it
    start = time.perf_counter()
    for _ in range(batches):
        next(it)
    rate = batches * batch_size / (time.perf_counter() - start)
    if stats is not None:
        stats["main_cpu_ms_per_example"] = (
            1e3 * (time.process_time() - cpu) / (batches * batch_size)
        )
    del it  # stops the worker processes
    return first, rate


def cores() -> int:
    return len(os.sched_getaffinity(0))


def markdown(result: dict) -> str:
    s = result["setup"]
    lines = [
        "# grain training loader: examples/s against worker_count",
        "",
        f"{result['dataset']}; batch {s['batch_size']}, {s['batches']} batches timed after "
        f"the first, worker_buffer_size {s['buffer']}, {s['read_threads']} read threads; "
        f"best of {s['repeats']}; {result['machine']['cores']} cores, load average "
        f"{result['loadavg'][0]} before, {result['loadavg'][1]} after.",
        "",
        f"| stage | first batch s | examples/s | x worker_count={s['workers'][0]} "
        "| main CPU ms/example |",
        "|---|---:|---:|---:|---:|",
        f"| data source (1 thread) | | {result['source_rate']:.0f} | | |",
    ]
    for r in result["rows"]:
        lines.append(
            f"| loader, worker_count={r['workers']} | {r['first_batch_s']:.2f} | "
            f"{r['rate']:.0f} | {r['ratio']:.2f}x | "
            f"{r['main_cpu_ms_per_example']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=None, help="a built TFDS dataset (default: generate one)")
    parser.add_argument(
        "--workers", type=int, nargs="+", default=None, help="default: 0 1 2 and the cores"
    )
    parser.add_argument("--buffer", type=int, default=2, help="worker_buffer_size (batches)")
    parser.add_argument("--read-threads", type=int, default=8)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--batches", type=int, default=None, help="default 20 (--small: 6)")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--small", action="store_true", help="a quick run")
    parser.add_argument("--takes", type=int, default=4)
    parser.add_argument("--frames", type=int, default=None, help="default 80 (--small: 40)")
    parser.add_argument("--tasks", type=int, default=8)
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--out", default="runs/benchmarks", help="folder for the .json and .md")
    args = parser.parse_args(argv)
    workers = sorted(set(args.workers if args.workers is not None else [0, 1, 2, cores()]))
    batches = args.batches or (6 if args.small else 20)
    frames = args.frames or (40 if args.small else 80)

    with tempfile.TemporaryDirectory() as tmp:
        if args.data is None:
            start = time.perf_counter()
            data = generate(
                pathlib.Path(tmp),
                takes=args.takes,
                frames=frames,
                tasks=args.tasks,
                image_size=args.image_size,
            )
            print(
                f"generated and built {args.takes * frames} examples in "
                f"{time.perf_counter() - start:.1f}s"
            )
        else:
            data = args.data
        table = ip.load_task_table(data)
        dataset = (
            f"dataset {ip.dataset_dir(data)}: image {table['image_size']}px, "
            f"T={table['num_targets']}, batch {args.batch_size}"
        )
        if args.data is None:
            dataset = (
                f"generated dataset: {args.takes * frames} examples, image "
                f"{table['image_size']}px, T={table['num_targets']}"
            )
        print(dataset)
        ratio = f"x w={workers[0]}"
        print(f"{'stage':<28}{'first batch s':>14}{'examples/s':>12}{ratio:>8}{'main ms/ex':>12}")
        before = os.getloadavg()[0]
        source_rate = max(time_source(data, batches * args.batch_size) for _ in range(args.repeats))
        print(f"{'data source (1 thread)':<28}{'':>14}{source_rate:>12.0f}")
        rows = []
        for w in workers:
            runs = []
            for _ in range(args.repeats):
                stats = {}
                first, rate = time_loader(
                    data,
                    batch_size=args.batch_size,
                    batches=batches,
                    workers=w,
                    buffer=args.buffer,
                    read_threads=args.read_threads,
                    stats=stats,
                )
                runs.append({"workers": w, "first_batch_s": first, "rate": rate, **stats})
            best = max(runs, key=lambda r: r["rate"])
            best["ratio"] = best["rate"] / (rows[0]["rate"] if rows else best["rate"])
            rows.append(best)
            stage = f"loader, worker_count={w}"
            print(
                f"{stage:<28}{best['first_batch_s']:>14.2f}{best['rate']:>12.0f}"
                f"{best['ratio']:>7.2f}x{best['main_cpu_ms_per_example']:>12.2f}"
            )
        after = os.getloadavg()[0]
    result = {
        "setup": {
            "batch_size": args.batch_size,
            "batches": batches,
            "buffer": args.buffer,
            "read_threads": args.read_threads,
            "repeats": args.repeats,
            "workers": workers,
        },
        "dataset": dataset,
        "machine": {"cores": cores(), "python": platform.python_version()},
        "loadavg": [round(before, 2), round(after, 2)],
        "source_rate": source_rate,
        "rows": rows,
    }
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "input_pipeline.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / "input_pipeline.md").write_text(markdown(result))
    print(f"wrote {out / 'input_pipeline.md'} and {out / 'input_pipeline.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
