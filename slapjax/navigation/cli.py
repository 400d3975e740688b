"""`python -m slapjax navigate`: a flag parser over `slapjax.navigation.navigate`."""

from __future__ import annotations

import argparse
import json
import os
import sys

from slapjax import checkpoints, navigation, train
from slapjax import config as config_lib


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m slapjax navigate",
        description=navigation.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    train.add_experiment_flags(parser)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="report folder (default: WORKDIR/navigation)")
    parser.add_argument("--root", default=None, help="synthetic root (default: the experiment's)")
    parser.add_argument("--plots", type=int, default=4, help="episodes to plot")
    parser.add_argument(
        "--radius", type=float, default=navigation.ROBOT_RADIUS, help="robot radius (m)"
    )
    parser.add_argument(
        "--start",
        choices=navigation.START_MODES,
        default="station",
        help="where episodes start: at another station's spot facing it, as "
        "the demonstrations' still frames do (default), or anywhere on the "
        "free floor with any heading",
    )
    parser.add_argument(
        "--mixture-workdir",
        default=None,
        metavar="DIR",
        help="a second run folder, normally the mixture run (model.modes > 1, e.g. "
        "runs/synthetic_modes), navigated on the same episodes (same tasks, starts and "
        "views) as --workdir's run; it must have the same unseen tasks in the same held-in "
        "kitchens. navigation.json gains `modes` (success and SPL of --workdir's run as "
        "'unimodal' and this one as 'mixture', on multi-station and on single-station "
        "tasks, paired) and `mixture` (its summary and episodes); its figures are "
        "*_mixture.png",
    )
    parser.add_argument(
        "--tasks",
        choices=navigation.TASK_SETS,
        default="unseen",
        help="which tasks the episodes draw from: the held-in kitchens' unseen tasks "
        "(default), or every task of theirs done at two or more stations in its take "
        "(multi_station; mostly seen tasks, from the robot's new views)",
    )
    args = parser.parse_args(argv)
    # The run folder holds its experiment's config: --exp only names the default folder.
    workdir = args.workdir or config_lib.run_folder(args.exp)
    out = args.out or os.path.join(workdir, "navigation")
    command = "python -m slapjax navigate " + " ".join(argv if argv is not None else sys.argv[1:])
    try:
        _, summary = navigation.navigate(
            workdir,
            episodes=args.episodes,
            seed=args.seed,
            out=out,
            root=args.root,
            plots=args.plots,
            radius=args.radius,
            start=args.start,
            command=command,
            mixture=args.mixture_workdir,
            tasks=args.tasks,
        )
    except (
        navigation.NavigationError,
        config_lib.ConfigError,
        train.TrainingError,
        checkpoints.RunError,
        FileNotFoundError,
    ) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    print(f"report: {os.path.join(out, 'navigation.md')}")
    return 0
