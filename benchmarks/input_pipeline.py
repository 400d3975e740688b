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
import pathlib
import sys
import tempfile

from benchmarks import common
from data_pipeline import builder, fake_scenes
from slapjax import input_pipeline as ip


def generate(root: pathlib.Path, *, takes: int, frames: int, tasks: int, image_size: int):
    """A TFDS dataset under `root` of `takes` fake scenes of noisy JPEGs (flat images would
    decode unrealistically fast); returns what `builder.build` returns."""
    spec = [(f"bench_k{t % 2}_{t}", f"bench/{t % 2}", frames, tasks) for t in range(takes)]
    fake_scenes.write_scenes(root / "data", spec, image_size=image_size, noise=40.0)
    return builder.build(root / "data", root / "tfds")


def time_source(data_dir, n: int) -> float:
    source = ip.data_source(data_dir)
    n = min(n, len(source))
    with common.timer() as t:
        for i in range(n):
            source[i]
    return n / t.s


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
    with common.timer() as first:
        next(it)
    with common.timer() as rest:  # CPU time: this process, every thread of it
        for _ in range(batches):
            next(it)
    rate = batches * batch_size / rest.s
    if stats is not None:
        stats["main_cpu_ms_per_example"] = 1e3 * rest.cpu_s / (batches * batch_size)
    del it  # stops the worker processes
    return first.s, rate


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


def run(
    *,
    data=None,
    workers=None,
    buffer: int = 2,
    read_threads: int = 8,
    batch_size: int = 32,
    batches: int = 20,
    repeats: int = 1,
    takes: int = 4,
    frames: int = 80,
    tasks: int = 8,
    image_size: int = 224,
) -> dict:
    """The data source's rate and the loader's at each worker count (default 0, 1, 2 and the
    cores), on `data` or a generated dataset."""
    workers = sorted(set(workers if workers is not None else [0, 1, 2, common.cores()]))
    with tempfile.TemporaryDirectory() as tmp:
        if data is None:
            with common.timer() as t:
                data = generate(
                    pathlib.Path(tmp), takes=takes, frames=frames, tasks=tasks,
                    image_size=image_size,
                )  # fmt: skip
            print(f"generated and built {takes * frames} examples in {t.s:.1f}s")
            generated = True
        else:
            generated = False
        table = ip.load_task_table(data)
        dataset = (
            f"dataset {ip.dataset_dir(data)}: image {table['image_size']}px, "
            f"T={table['num_targets']}, batch {batch_size}"
        )
        if generated:
            dataset = (
                f"generated dataset: {takes * frames} examples, image "
                f"{table['image_size']}px, T={table['num_targets']}"
            )
        print(dataset)
        ratio = f"x w={workers[0]}"
        print(f"{'stage':<28}{'first batch s':>14}{'examples/s':>12}{ratio:>8}{'main ms/ex':>12}")
        before = common.loadavg()[0]
        source_rate = max(time_source(data, batches * batch_size) for _ in range(repeats))
        print(f"{'data source (1 thread)':<28}{'':>14}{source_rate:>12.0f}")
        rows = []
        for w in workers:
            runs = []
            for _ in range(repeats):
                stats = {}
                first, rate = time_loader(
                    data, batch_size=batch_size, batches=batches, workers=w, buffer=buffer,
                    read_threads=read_threads, stats=stats,
                )  # fmt: skip
                runs.append({"workers": w, "first_batch_s": first, "rate": rate, **stats})
            best = max(runs, key=lambda r: r["rate"])
            best["ratio"] = best["rate"] / (rows[0]["rate"] if rows else best["rate"])
            rows.append(best)
            stage = f"loader, worker_count={w}"
            print(
                f"{stage:<28}{best['first_batch_s']:>14.2f}{best['rate']:>12.0f}"
                f"{best['ratio']:>7.2f}x{best['main_cpu_ms_per_example']:>12.2f}"
            )
        after = common.loadavg()[0]
    return {
        "setup": {
            "batch_size": batch_size,
            "batches": batches,
            "buffer": buffer,
            "read_threads": read_threads,
            "repeats": repeats,
            "workers": workers,
        },
        "dataset": dataset,
        "machine": common.machine(),
        "loadavg": [before, after],
        "source_rate": source_rate,
        "rows": rows,
    }


def figures(result: dict) -> dict:
    out = {"data source examples/s": result["source_rate"]}
    out.update({f"loader w={r['workers']} examples/s": r["rate"] for r in result["rows"]})
    return out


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
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    result = run(
        data=args.data,
        workers=args.workers,
        buffer=args.buffer,
        read_threads=args.read_threads,
        batch_size=args.batch_size,
        batches=args.batches or (6 if args.small else 20),
        repeats=args.repeats,
        takes=args.takes,
        frames=args.frames or (40 if args.small else 80),
        tasks=args.tasks,
        image_size=args.image_size,
    )
    common.finish(args, "input_pipeline", result, markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
