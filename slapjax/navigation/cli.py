"""`python -m slapjax navigate`: a flag parser over `slapjax.navigation.navigate`."""

from __future__ import annotations

import argparse
import json
import os
import sys

from slapjax import checkpoints, fusion, navigation, train
from slapjax import config as config_lib


def _look_around(text: str | None, table: bool) -> tuple[int, ...]:
    """--look-around's numbers of views (NavigationError naming the value)."""
    if text is None:
        return navigation.TABLE_LOOK_AROUND if table else (1,)
    try:
        views = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise navigation.NavigationError(
            f"--look-around {text!r}: give a number of views (a comma list with --table)"
        ) from None
    if any(v < 1 for v in views):
        raise navigation.NavigationError(f"--look-around {text!r}: views must be >= 1")
    if len(views) > 1 and not table:
        raise navigation.NavigationError(
            f"--look-around {text!r}: one number of views per setting (a list needs --table)"
        )
    return views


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
    parser.add_argument(
        "--plots", type=int, default=None, help="episodes to plot (default 4; 2 per --table cell)"
    )
    parser.add_argument(
        "--radius", type=float, default=navigation.ROBOT_RADIUS, help="robot radius (m)"
    )
    parser.add_argument(
        "--start",
        choices=navigation.START_MODES,
        default=None,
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
        default=None,
        help="which tasks the episodes draw from: the held-in kitchens' unseen tasks "
        "(default), their seen tasks done at one station (seen), every task of theirs done "
        "at two or more stations in its take (multi_station; mostly seen tasks, from the "
        "robot's new views), or every task of theirs (all)",
    )
    parser.add_argument(
        "--look-around",
        default=None,
        metavar="N",
        help="views per episode: the robot turns on the spot and takes N views at equal "
        "headings, fuses their predictions (the product of the Gaussians; a mixture run "
        "merges every view's modes) and then plans (default 1: one view). With --table a "
        "comma list, one table per N (default 1,4)",
    )
    parser.add_argument(
        "--fusion",
        choices=fusion.RULES,
        default=navigation.DEFAULT_FUSION,
        help="with --look-around N > 1, which views enter the fusion: the one most like the "
        "run's training images in its own E_V (familiar, the default), every view (product, "
        "the fusion before), those whose own prediction lies in their field of view "
        "(in_view), or those that agree with the most other views (consensus); "
        "slapjax.fusion",
    )
    parser.add_argument(
        "--table",
        action="store_true",
        help="navigate the table of what a robot meets (what `make navigate` writes): seen "
        "and unseen tasks x station and free starts, --episodes each, per N of "
        "--look-around; OUT/navigation.json and .md hold the table, "
        "OUT/look_around_N/TASKS_START/ each cell's own report (not with --tasks, --start "
        "or --mixture-workdir, which name one setting)",
    )
    args = parser.parse_args(argv)
    args.plots_given = args.plots is not None
    args.plots = 4 if args.plots is None else args.plots
    # The run folder holds its experiment's config: --exp only names the default folder.
    workdir = args.workdir or config_lib.run_folder(args.exp)
    out = args.out or os.path.join(workdir, "navigation")
    command = "python -m slapjax navigate " + " ".join(argv if argv is not None else sys.argv[1:])
    try:
        views = _look_around(args.look_around, args.table)
        if args.table:
            if args.mixture_workdir:
                raise navigation.NavigationError(
                    "--table navigates one run; compare --mixture-workdir on one setting "
                    "(without --table)"
                )
            if args.tasks or args.start:
                raise navigation.NavigationError(
                    "--table navigates its own tasks and starts (seen and unseen, station and "
                    "free); --tasks and --start name one setting (without --table)"
                )
            table = navigation.navigate_table(
                workdir,
                episodes=args.episodes,
                seed=args.seed,
                out=out,
                root=args.root,
                plots=args.plots if args.plots_given else 2,
                radius=args.radius,
                look_around=views,
                command=command,
                fusion_rule=args.fusion,
            )
            print(json.dumps(table["tables"], indent=1))
            print(f"report: {os.path.join(out, 'navigation.md')}")
            return 0
        _, summary = navigation.navigate(
            workdir,
            episodes=args.episodes,
            seed=args.seed,
            out=out,
            root=args.root,
            plots=args.plots,
            radius=args.radius,
            start=args.start or "station",
            command=command,
            mixture=args.mixture_workdir,
            tasks=args.tasks or "unseen",
            look_around=views[0],
            fusion_rule=args.fusion,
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
