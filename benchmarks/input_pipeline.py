"""Examples per second from the TFDS data source through grain batching.

    .venv/bin/python benchmarks/input_pipeline.py [--data TFDS_DIR] [--workers 0 2]

Without --data it generates prepared scenes (noisy 224x224 JPEGs, so decoding
costs what a real image costs) and builds a dataset in a temporary folder.
Prints one row per stage: the bare data source (read + JPEG decode, one
thread) and the training loader at each worker_count (read, decode, convert,
batch). The first batch of a loader (worker start-up) is timed separately.
"""

from __future__ import annotations

import argparse
import pathlib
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


def time_loader(data_dir, *, batch_size: int, batches: int, workers: int):
    loader = ip.make_train_loader(
        data_dir,
        batch_size=batch_size,
        seed=0,
        heldout=None,
        worker_count=workers,
        process_index=0,
        process_count=1,
    )
    it = iter(loader)
    start = time.perf_counter()
    next(it)
    first = time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(batches):
        next(it)
    rate = batches * batch_size / (time.perf_counter() - start)
    del it  # stops the worker processes
    return first, rate


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=None, help="a built TFDS dataset (default: generate one)")
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--batches", type=int, default=20)
    parser.add_argument("--takes", type=int, default=4)
    parser.add_argument("--frames", type=int, default=80)
    parser.add_argument("--tasks", type=int, default=8)
    parser.add_argument("--image-size", type=int, default=224)
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        if args.data is None:
            start = time.perf_counter()
            data = generate(
                pathlib.Path(tmp),
                takes=args.takes,
                frames=args.frames,
                tasks=args.tasks,
                image_size=args.image_size,
            )
            print(
                f"generated and built {args.takes * args.frames} examples in "
                f"{time.perf_counter() - start:.1f}s"
            )
        else:
            data = args.data
        table = ip.load_task_table(data)
        print(
            f"dataset {ip.dataset_dir(data)}: image {table['image_size']}px, "
            f"T={table['num_targets']}, batch {args.batch_size}"
        )
        print(f"{'stage':<28}{'first batch s':>14}{'examples/s':>12}")
        print(
            f"{'data source (1 thread)':<28}{'':>14}"
            f"{time_source(data, args.batches * args.batch_size):>12.0f}"
        )
        for w in args.workers:
            first, rate = time_loader(
                data, batch_size=args.batch_size, batches=args.batches, workers=w
            )
            print(f"{f'loader, worker_count={w}':<28}{first:>14.2f}{rate:>12.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
