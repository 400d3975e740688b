"""Task-directed navigation in the synthetic kitchens (the paper's section V).

    make navigate EXP=synthetic             # the table below, for 1 and 4 views
    python -m slapjax navigate --exp synthetic [--workdir runs/synthetic] [--episodes 100] \
        [--seed 0] [--out runs/synthetic/navigation] [--tasks unseen|seen|multi_station|all] \
        [--start station|free] [--look-around N] [--fusion product|in_view|consensus|familiar]
    python -m slapjax navigate --exp synthetic --table [--look-around 1,4] [--fusion RULE]

An episode: a robot stands where a person could work (by default another
station's standing spot, facing it, like the demonstrations' still frames;
`--start free`: any free pose and heading) in a held-in kitchen and is given
a task (`--tasks`: by default an unseen one; `seen`: a seen one done at one
station; `multi_station`; `all`). It renders its own egocentric view (the kitchens'
renderer, camera at head height with a slight downward pitch, as the training
frames are), predicts the task's region with the trained model, picks as goal
the reachable cell nearest the predicted mean, and plans a collision-free path
to it on an occupancy grid. With `--look-around N` it first turns on the spot
and takes N views at equal headings (the first its start heading), and fuses
their predictions in the world frame (`slapjax.fusion`: the product of the
Gaussians; a mixture run merges every view's modes) before choosing the goal.
`--fusion` picks which of the N views enter (`fusion.RULES`): the one most like the run's
training images (familiar, the default: `familiar.Familiarity`; a model trained on d_F
answers a confident sigma from every view, so precision alone cannot tell them apart),
every view (product, the fusion before), those whose prediction lies in their own field of
view (in_view), or those that agree with the most others (consensus).

`--table` (what `make navigate` runs) navigates the four cells a robot meets,
seen and unseen tasks x station and free starts, `--episodes` each with the
same seed, for each N of `--look-around` (default 1 and 4; the cells' episodes are
the same for every N, so the views are compared on the same episodes);
OUT/navigation.json and .md hold the table (`report.write_table`), and every
cell writes its own one-setting report in OUT/look_around_N/TASKS_START/. The kitchens' ground truth
(`synth_ground_truth.json`, read by `slapjax.sim.ground_truth`) gives the
boxes; the truth for a task is its region in the dataset's task table
(`tasks.json`: the Gaussian fitted to where the person stood).

The grid (`grid`) keeps the robot's centre `radius + margin` from every box
below 1.2 m and the walls, measured exactly; the planner (`planner`) finds
shortest 8-connected paths with Dijkstra and checks each path exactly against
the boxes; a collision is clearance below the robot radius.

Metrics (navigation.json, navigation.md):
  * success: the path ends within max(sigma_true, 0.3 m) of the true region's
    mean on the ground plane. The synthetic regions are tight (sigma of a few
    centimetres), so 0.3 m, about a robot's radius, is what "at the task" means.
  * SPL (success weighted by path length): mean of S * l / max(p, l), with p
    the path's length and l the shortest path from the start to the success
    disc (on the same grid, so the grid's metric cancels).
  * path ratio p / l over successful episodes, final distance to the true mean,
    the predicted region's error, and collisions (must be 0).
  * heading (a run trained with model.heading, on a task table with headings): the robot
    ends turned to its predicted heading of the goal (`facing`); success with heading is
    success with that heading within 30 degrees of the true one (the task table's heading
    of the task's mode nearest the path's end), beside success; the same for the path's
    arrival direction, what a robot without a heading faces (summary
    `heading_success_rate`, `heading_success_ratio` of success, `path_heading_success_rate`,
    median errors in degrees over the successes; each episode's `heading`). Runs without a
    heading report exactly as before.

A task obstacle (`slapjax.obstacles`, built by `task_obstacles`) can be passed
as a region to avoid: the cells within the robot radius (plus margin) of it are
blocked.

Mixture regions (`modes`): a run with model.modes = K > 1 goes to its heaviest
mode with a reachable cell (`modes.choose_goal`), and its task obstacle bounds
every mode of weight >= 0.05. A task whose take did it at two or more stations
(the ground truth's takes[].modes) succeeds at any of them (within 0.3 m of
where the person stood there). `--mixture-workdir RUN2` navigates a second run
on the same episodes (same tasks, starts and views) and navigation.json gains
`modes` (success and SPL of both runs on multi-station and on single-station
tasks, with paired counts and McNemar's exact test) and `mixture` (the second
run's summary and episodes). A unimodal run alone on kitchens without
multi-station tasks navigates and reports exactly as before.

The package: grid, planner, episodes (views, episodes, starts, summary), modes
(mixture goals, true stations, the comparison), facing (headings), task_obstacles, plots, report
(navigation.json and .md), cli (the command); `navigate(workdir, ...)` runs it
all and returns the episodes and the summary.
"""

from __future__ import annotations

import os

import numpy as np

from slapjax import fusion, input_pipeline
from slapjax.navigation import familiar, modes
from slapjax.navigation.episodes import (
    CAMERA_HEIGHT,
    CAMERA_PITCH,
    MIN_START_DISTANCE,
    START_MODES,
    SUCCESS_RADIUS,
    Episode,
    look_around_cameras,
    robot_camera,
    run_episode,
    run_episodes,
    sample_start,
    sample_station_start,
    spl_term,
    success_radius,
    summarize,
)
from slapjax.navigation.grid import (
    ROBOT_RADIUS,
    Grid,
    NavigationError,
    grid_from_boxes,
    grid_from_kitchen,
    grid_from_occupancy,
)
from slapjax.navigation.planner import Planner, PlanResult, collides, path_clearance
from slapjax.navigation.plots import plot_episode, plot_obstacle
from slapjax.navigation.report import write_report, write_table
from slapjax.navigation.task_obstacles import (
    TASK_SET,
    demo_summary,
    demo_tasks,
    nearest_keystep_tasks,
    obstacle_demo,
)
from slapjax.run import Run
from slapjax.selection import Selection
from slapjax.sim import ground_truth
from slapjax.sim.render import render_view

__all__ = [
    "CAMERA_HEIGHT",
    "CAMERA_PITCH",
    "MIN_START_DISTANCE",
    "ROBOT_RADIUS",
    "START_MODES",
    "SUCCESS_RADIUS",
    "DEFAULT_FUSION",
    "TABLE_LOOK_AROUND",
    "TABLE_TASKS",
    "TASK_SET",
    "TASK_SETS",
    "Episode",
    "Grid",
    "NavigationError",
    "PlanResult",
    "Planner",
    "cell_name",
    "collides",
    "demo_summary",
    "demo_tasks",
    "grid_from_boxes",
    "grid_from_kitchen",
    "grid_from_occupancy",
    "look_around_cameras",
    "modes",
    "navigate",
    "navigate_table",
    "nearest_keystep_tasks",
    "obstacle_demo",
    "path_clearance",
    "plot_episode",
    "plot_obstacle",
    "robot_camera",
    "run_episode",
    "run_episodes",
    "sample_start",
    "sample_station_start",
    "spl_term",
    "success_radius",
    "summarize",
    "write_report",
    "write_table",
]


# Which of N > 1 views enter the fusion (`slapjax.fusion.RULES`): the one most like the run's
# training images. Measured on the demo's run (README, Navigation) it beats the product of
# every view in all four cells of the table (43 against 15 successes in 400 episodes);
# `--fusion product` is the fusion before.
DEFAULT_FUSION = "familiar"


def _synthetic_root(config) -> str:
    for field in ("synthetic", "smoke"):
        if field in config and "root" in config[field]:
            return config[field].root
    raise NavigationError(
        "the experiment names no synthetic kitchens (config.synthetic.root); navigation runs "
        "in the synthetic kitchens only; pass --root"
    )


def _command(
    workdir,
    episodes,
    seed,
    out,
    root,
    plots,
    radius,
    start,
    mixture=None,
    tasks="unseen",
    look_around=1,
    fusion_rule=DEFAULT_FUSION,
) -> str:
    """The command line that runs what a `navigate(...)` call ran (for the report)."""
    flags = [f"--workdir {workdir}", f"--episodes {episodes}", f"--seed {seed}"]
    flags += [f"--out {out}"] + ([f"--root {root}"] if root else [])
    flags += [f"--plots {plots}", f"--radius {radius:g}", f"--start {start}"]
    flags += [f"--mixture-workdir {mixture}"] if mixture else []
    flags += [f"--tasks {tasks}"] if tasks != "unseen" else []
    flags += [f"--look-around {look_around}"] if look_around != 1 else []
    flags += [f"--fusion {fusion_rule}"] if fusion_rule != DEFAULT_FUSION else []
    return "python -m slapjax navigate " + " ".join(flags)


# Which tasks episodes draw from, all in the held-in kitchens: the unseen ones (the default),
# the seen ones done at one station, those done at two or more stations (seen or not), all.
TASK_SETS = ("unseen", "seen", "multi_station", "all")
# The table (`navigate_table`, `make navigate`): these task sets x START_MODES, per N views.
TABLE_TASKS = ("seen", "unseen")
TABLE_LOOK_AROUND = (1, 4)


def _unseen_tasks(config) -> tuple[dict, list[str], list[dict]]:
    """(task table, held-in kitchens, their unseen task-table rows) of a run's dataset."""
    table = input_pipeline.load_task_table(config.data.dir)
    held_in = sorted(set(Selection.from_config(config).kitchens_of(table)))
    tasks = [t for t in table["tasks"] if not t["seen"] and t["kitchen"] in held_in]
    return table, held_in, tasks


def _task_set(task_set: str, table: dict, held_in: list[str], truth) -> list[dict]:
    """The task-table rows of `task_set` (TASK_SETS) in the held-in kitchens.

    "seen" leaves out the tasks whose take did them at two or more stations (those are
    "multi_station"), as the issue's table of seen single-station tasks does; "unseen" keeps
    them (today's default episodes, a few of which are multi-station).
    """
    rows = [t for t in table["tasks"] if t["kitchen"] in held_in]

    def multi(t):
        if t["kitchen"] not in truth.kitchens:
            return False
        return len(modes.true_stations(truth.raw, truth.kitchens, t)) > 1

    if task_set == "unseen":
        return [t for t in rows if not t["seen"]]
    if task_set == "seen":
        return [t for t in rows if t["seen"] and not multi(t)]
    if task_set == "multi_station":
        return [t for t in rows if multi(t)]
    return rows


def _same_tasks(a: list[dict], b: list[dict]) -> bool:
    def key(t):
        return (t["index"], t["kitchen"], t.get("take_name"), str(t["task_id"]), t["description"])

    return [key(t) for t in a] == [key(t) for t in b]


class _Views:
    """The renderer, remembering each view: a second run navigates the same episodes from
    the same images without rendering them again."""

    def __init__(self):
        self.images = {}

    def __call__(self, kitchen, T, size):
        key = (kitchen.key, np.asarray(T, np.float64).tobytes(), int(size))
        if key not in self.images:
            self.images[key] = render_view(kitchen, T, size)
        return self.images[key]


def _load(workdir: str, root: str | None):
    """(run, ground truth, task table, held-in kitchens) of a run folder."""
    run = Run.from_workdir(workdir)
    try:
        truth = ground_truth.load(root or _synthetic_root(run.config))
    except ground_truth.GroundTruthError as e:
        raise NavigationError(f"{e}; navigation needs the synthetic kitchens") from e
    table, held_in, _ = _unseen_tasks(run.config)
    return run, truth, table, held_in


def _check(episodes: int, tasks: str, look_around: int, fusion_rule: str = "product") -> None:
    if episodes < 1:
        raise NavigationError(f"--episodes must be >= 1, got {episodes}")
    if tasks not in TASK_SETS:
        raise NavigationError(f"--tasks must be one of {', '.join(TASK_SETS)}, got {tasks!r}")
    if look_around < 1:
        raise NavigationError(f"--look-around must be >= 1, got {look_around}")
    if fusion_rule not in fusion.RULES:
        raise NavigationError(
            f"--fusion must be one of {', '.join(fusion.RULES)}, got {fusion_rule!r}"
        )


def navigate(
    workdir: str,
    *,
    episodes: int = 100,
    seed: int = 0,
    out: str | None = None,
    root: str | None = None,
    plots: int = 4,
    radius: float = ROBOT_RADIUS,
    start: str = "station",
    command: str | None = None,
    progress: bool = True,
    mixture: str | None = None,
    tasks: str = "unseen",
    look_around: int = 1,
    fusion_rule: str = DEFAULT_FUSION,
) -> tuple[list[Episode], dict]:
    """Navigation episodes of the trained run in `workdir`: (episodes, summary).

    The run's experiment names the synthetic kitchens (`root` overrides) and
    the dataset whose task table gives the tasks; episodes happen in its
    held-in kitchens (`slapjax.selection`). With `out`, also writes
    navigation.json and navigation.md there, with `plots` episode figures and
    the task-obstacle figure; `command` is the command line the report names
    (default: the flags equivalent to this call).

    `mixture`: a second run folder (normally the mixture run) navigated on the same
    episodes; it must have the same unseen tasks in the same held-in kitchens. Then,
    and when some episode's task is a multi-station one, the summary gains "modes"
    (`modes.compare`; navigation.json's top-level `modes`).

    `tasks` (TASK_SETS): "unseen" (the default: the held-in kitchens' unseen tasks),
    "seen" (their seen tasks done at one station), "multi_station" (every task of theirs,
    seen or not, whose take did it at two or more stations: the episodes that tell a
    mixture from one region, few of which are unseen) or "all" (every task of theirs).

    `look_around`: views per episode, at equal headings from the start, fused before
    planning (`run_episode`); 1 (the default) is one view, as before. `fusion_rule`: which
    of them enter the fusion (`slapjax.fusion.RULES`; DEFAULT_FUSION, "familiar": the view
    most like the run's training images; "product": all of them, the fusion before).
    """
    _check(episodes, tasks, look_around, fusion_rule)
    run, truth, table, held_in = _load(workdir, root)
    mix_run = None
    if mixture is not None:
        mix_run = Run.from_workdir(mixture)
        _, mix_held_in, mix_tasks = _unseen_tasks(mix_run.config)
        _, _, unseen = _unseen_tasks(run.config)
        if mix_held_in != held_in or not _same_tasks(unseen, mix_tasks):
            raise NavigationError(
                f"--mixture-workdir {mixture}: its held-in kitchens and unseen tasks "
                f"({len(mix_held_in)} kitchens, {len(mix_tasks)} tasks, from "
                f"{mix_run.config.data.dir}) are not those of --workdir {workdir} "
                f"({len(held_in)}, {len(unseen)}, from {run.config.data.dir}); compare runs "
                "trained on the same dataset and selection"
            )
    if command is None:
        command = _command(
            workdir,
            episodes,
            seed,
            out,
            root,
            plots,
            radius,
            start,
            mixture,
            tasks,
            look_around,
            fusion_rule,
        )
    return _navigate(
        run,
        truth,
        table,
        held_in,
        workdir=workdir,
        episodes=episodes,
        seed=seed,
        out=out,
        plots=plots,
        radius=radius,
        start=start,
        command=command,
        progress=progress,
        mix_run=mix_run,
        mixture=mixture,
        task_set=tasks,
        look_around=look_around,
        fusion_rule=fusion_rule,
        views=_Views() if mix_run is not None else None,
    )


def _navigate(
    run,
    truth,
    table,
    held_in,
    *,
    workdir,
    episodes,
    seed,
    out,
    plots,
    radius,
    start,
    command,
    progress,
    mix_run,
    mixture,
    task_set,
    look_around,
    views,
    obstacle: bool = True,
    fusion_rule: str = DEFAULT_FUSION,
    familiarity=None,
) -> tuple[list[Episode], dict]:
    """`navigate` on a loaded run: one setting (task set, start, views); see `navigate`.

    views: the renderer (a `_Views` shares images between runs and settings; None renders
    afresh); obstacle: whether the report draws the task-obstacle figure; familiarity: the
    run's `familiar.Familiarity` for fusion_rule "familiar" (None: made here when needed).
    """
    config = run.config
    tasks = _task_set(task_set, table, held_in, truth)
    if not tasks:
        what = {"multi_station": "multi-station task"}.get(task_set, f"{task_set} task")
        raise NavigationError(f"{config.data.dir}: no {what} in a held-in kitchen ({held_in})")
    # Multi-station tasks: their take did them at two or more stations (ground truth).
    true_modes = {}
    for t in tasks:
        if t["kitchen"] in truth.kitchens:
            stations = modes.true_stations(truth.raw, truth.kitchens, t)
            if len(stations) > 1:
                true_modes[t["index"]] = stations
    image_size = int(config.data.image_size)
    if out is not None:
        os.makedirs(out, exist_ok=True)

    def episodes_of(model):
        score = familiarity if model is run else None
        if fusion_rule == "familiar" and look_around > 1 and score is None:
            score = familiar.Familiarity(model, progress=progress)
        return run_episodes(
            model,
            truth.kitchens,
            truth.heights,
            tasks,
            episodes=episodes,
            seed=seed,
            image_size=image_size,
            radius=radius,
            render=views,
            keep_images=plots if out is not None else 0,
            progress=progress,
            start_mode=start,
            true_modes=true_modes,
            look_around=look_around,
            fusion_rule=fusion_rule,
            familiarity=score,
        )

    result = episodes_of(run)
    mix_result = None if mix_run is None else episodes_of(mix_run)
    summary = summarize(result)
    modes_entry = None
    if mix_run is not None or any(e.true_modes is not None for e in result):
        info = {"unimodal": {"workdir": workdir, "modes": modes.num_modes(run)}}
        if mix_run is not None:
            info["mixture"] = {"workdir": mixture, "modes": modes.num_modes(mix_run)}
        modes_entry = modes.compare(result, mix_result, info)
        summary["modes"] = modes_entry
    if out is None:
        return result, summary

    figures = []
    for i in range(min(plots, len(result))):
        for suffix, eps in (("", result), ("_mixture", mix_result)):
            if eps is None:
                continue
            kitchen = truth.kitchens[eps[i].kitchen]
            p = os.path.join(out, f"episode_{i:02d}{suffix}.png")
            plot_episode(eps[i], kitchen, grid_from_kitchen(kitchen, radius=radius), p)
            figures.append(p)
    # The task obstacle in the first held-in kitchen with a stove task and a sink task.
    demos = {}
    found = None
    if obstacle:
        kitchens = [k for k in held_in if k in truth.kitchens]
        found = demo_tasks(kitchens, table["tasks"], truth.keysteps)
    if found is not None:
        key, nearest = found
        stations = [true_modes.get(t["index"]) for t in nearest]
        centres = [None if s is None else np.stack([c for _, c in s]) for s in stations]
        for suffix, model in (("", run), ("_mixture", mix_run)):
            if model is None:
                continue
            demo = obstacle_demo(
                model,
                truth.kitchens[key],
                nearest,
                image_size=image_size,
                height=truth.heights.get(key, CAMERA_HEIGHT),
                radius=radius,
                render=views,
                true_modes=centres,
            )
            p = os.path.join(out, f"task_obstacle{suffix}.png")
            plot_obstacle(demo, truth.kitchens[key], p, ", and ".join(t for t, _ in TASK_SET))
            figures.append(p)
            demos[suffix] = demo
    demo = demos.get("")
    setup = {
        "command": command,
        "workdir": workdir,
        "step": run.step,
        "seed": seed,
        "tasks": task_set,
        "start": start,
        "look_around": look_around,
        "fusion": fusion_rule,
        "kitchens": held_in,
        "robot_radius": radius,
        "camera_pitch": CAMERA_PITCH,
        "image_size": image_size,
        "success_radius": SUCCESS_RADIUS,
        "task_obstacle": None if demo is None else demo_summary(demo),
    }
    mixture_entry = None
    if mix_run is not None:
        setup["task_obstacle_mixture"] = (
            demo_summary(demos["_mixture"]) if "_mixture" in demos else None
        )
        mixture_entry = {
            "workdir": mixture,
            "step": mix_run.step,
            "modes": modes.num_modes(mix_run),
            "summary": summarize(mix_result),
            "episodes": [e.summary() for e in mix_result],
        }
    plain = {k: v for k, v in summary.items() if k != "modes"}
    rows = [e.summary() for e in result]
    write_report(out, plain, rows, setup, figures, modes=modes_entry, mixture=mixture_entry)
    return result, summary


def cell_name(tasks: str, start: str) -> str:
    """The key of a table cell: "seen_station", "unseen_free", ..."""
    return f"{tasks}_{start}"


def navigate_table(
    workdir: str,
    *,
    episodes: int = 100,
    seed: int = 0,
    out: str | None = None,
    root: str | None = None,
    plots: int = 2,
    radius: float = ROBOT_RADIUS,
    look_around=TABLE_LOOK_AROUND,
    command: str | None = None,
    progress: bool = True,
    fusion_rule: str = DEFAULT_FUSION,
) -> dict:
    """The table of what a robot meets: seen and unseen tasks (TABLE_TASKS) x station and
    free starts (START_MODES), for each number of views in `look_around`, `episodes`
    episodes per cell. Returns navigation.json's dict (report.write_table).

    Every cell is one `navigate` setting with the same seed (so N views and one view drive
    the same episodes, paired) and, with `out`, writes its own report in
    out/look_around_N/TASKS_START/ (the first cell with the task-obstacle figure); `out`
    gets navigation.json and navigation.md with the table. Views are rendered once and
    shared between the cells (the first of N views is the one-view episode's view).
    `fusion_rule`: which of the N views enter the fusion (`slapjax.fusion.RULES`).
    """
    look_around = tuple(int(n) for n in look_around)
    if not look_around:
        raise NavigationError("--look-around: give at least one number of views")
    for n in look_around:
        _check(episodes, "unseen", n, fusion_rule)
    run, truth, table, held_in = _load(workdir, root)
    views = _Views()
    setup = {
        "command": command
        or "python -m slapjax navigate --table "
        + f"--workdir {workdir} --episodes {episodes} --seed {seed} "
        + f"--look-around {','.join(map(str, look_around))}"
        + (f" --fusion {fusion_rule}" if fusion_rule != DEFAULT_FUSION else "")
        + (f" --out {out}" if out else ""),
        "workdir": workdir,
        "step": run.step,
        "seed": seed,
        "episodes": episodes,
        "look_around": list(look_around),
        "fusion": fusion_rule,
        "kitchens": held_in,
        "robot_radius": radius,
        "camera_pitch": CAMERA_PITCH,
        "image_size": int(run.config.data.image_size),
        "success_radius": SUCCESS_RADIUS,
    }
    cells = {n: {} for n in look_around}
    # The run's training images are embedded once for every cell of the familiar rule.
    score = None
    if fusion_rule == "familiar" and any(n > 1 for n in look_around):
        score = familiar.Familiarity(run, progress=progress)
    todo = [(t, s, n) for t in TABLE_TASKS for s in START_MODES for n in look_around]
    for k, (tasks, start, n) in enumerate(todo):
        # Cell by cell, each N of a cell after the other: a stopped table has whole pairs.
        name = cell_name(tasks, start)
        sub = os.path.join(f"look_around_{n}", name)
        cell_out = None if out is None else os.path.join(out, sub)
        flags = (workdir, episodes, seed, cell_out, root, plots, radius, start, None, tasks, n)
        flags += (fusion_rule,)
        cmd = _command(*flags)
        if progress:
            print(f"navigation: {tasks} tasks, {start} starts, {n} view(s)", flush=True)
        eps, summary = _navigate(
            run,
            truth,
            table,
            held_in,
            workdir=workdir,
            episodes=episodes,
            seed=seed,
            out=cell_out,
            plots=plots,
            radius=radius,
            start=start,
            command=cmd,
            progress=progress,
            mix_run=None,
            mixture=None,
            task_set=tasks,
            look_around=n,
            views=views,
            obstacle=k == 0,
            fusion_rule=fusion_rule,
            familiarity=score,
        )
        cells[n][name] = (eps, summary, None if out is None else sub)
        if out is not None and k + 1 < len(todo):  # the table so far, rewritten after each cell
            write_table(out, {**setup, "complete": False}, cells)
    return write_table(out, setup, cells)
