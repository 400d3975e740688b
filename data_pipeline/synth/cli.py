"""`python -m data_pipeline synth`: write the synthetic kitchens in the Ego-Exo4D layout.

    python -m data_pipeline synth --out ROOT [--kitchens 12] [--takes-per-kitchen 3]
        [--seed 0] [--image-size 96] [--fps 10] [--trajectory-rate 100] [--keysteps 6 12]

Then `python -m data_pipeline prepare --root ROOT --out DATA --rephrasings ROOT/rephrasings.json`
reads it like any Ego-Exo4D download. The command is a parser over
`data_pipeline.synth.dataset.generate`.
"""

from __future__ import annotations

import argparse
import sys
import time


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m data_pipeline synth", description=__doc__.split("\n")[0]
    )
    p.add_argument("--out", required=True, help="dataset root to write (created if missing)")
    p.add_argument("--kitchens", type=int, default=12)
    p.add_argument("--takes-per-kitchen", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--image-size", type=int, default=96, help="side of the square RGB frames (even)"
    )
    p.add_argument("--fps", type=float, default=10.0, help="video frame rate")
    p.add_argument(
        "--trajectory-rate", type=float, default=100.0, help="closed-loop trajectory rate (Hz)"
    )
    p.add_argument(
        "--keysteps",
        type=int,
        nargs=2,
        default=(6, 12),
        metavar=("MIN", "MAX"),
        help="keysteps per take, repeats included",
    )
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from data_pipeline.synth import dataset  # imported here so --help is instant

    t0 = time.time()
    try:
        summary = dataset.generate(
            args.out,
            kitchens=args.kitchens,
            takes_per_kitchen=args.takes_per_kitchen,
            seed=args.seed,
            image_size=args.image_size,
            fps=args.fps,
            traj_rate=args.trajectory_rate,
            keystep_range=tuple(args.keysteps),
            progress=not args.no_progress,
        )
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(dataset.summary_line(summary, args.out, time.time() - t0))
    return 0


if __name__ == "__main__":
    sys.exit(main())
