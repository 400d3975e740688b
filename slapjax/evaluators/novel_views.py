"""Views a robot has: Table I's cells `novel_view_seen_task` and `novel_view_unseen_task`.

Table I's images are the held-out still frames of the demonstrations: views a
person held while working at a station. A robot looks once from wherever it
stands. These two cells measure that, from one of two sources (the report
names which, `localization.novel_view.source`):

* "rendered", when the synthetic kitchens' ground truth is found (`--ground-truth`,
  else beside the run's data, `maps.default_ground_truth`): in each test kitchen,
  `VIEWS_PER_KITCHEN` poses on the free floor (`slapjax.sim.robot_views`: any
  heading, the camera at the kitchen's mean head height, pitched down within the
  demonstrators' range, no roll, at least `MIN_DISTANCE` m from every still frame
  of the kitchen's takes in the dataset, every standing spot of its takes in the
  ground truth and the takes' start), drawn with seed `VIEW_SEED` and rendered by
  the kitchens' renderer (once: they are kept in the dataset's folder,
  `<data.dir>/robot_views/`, which the synthetic data step fills). Each view is
  paired with every task of its kitchen (the
  task table's rows of the kitchen's takes), whose target is the task's region
  moved into the view's egocentric frame (`regions.region_to_ego`).
* "moving_frames", for a dataset without a renderer (real takes): the test
  records' held-out frames whose `still` is false (a dataset prepared with
  `--images all`), each with its take's tasks, as Table I's pairs.
* "none" when neither exists (real takes prepared with `--images still`): the
  cells are empty.

The methods are Table I's: each SLAP run embeds the views with its own E_V;
CLIP-NN predicts the viewer's position at the task's best frame of its take
(pretrained CLIP, as in Table I), moved into the view's frame. A cell's pairs
split by the task's seen flag (the take's 80/20 split). Per cell: d_F mean,
std and median per method, and paired t-tests (scipy.stats.ttest_rel) across
the cell's tasks, each task's d_F averaged over its views, of CLIP-NN against
each SLAP run and of the two SLAP runs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import os

import numpy as np

from slapjax import files, geometry, regions
from slapjax.evaluators import common
from slapjax.evaluators.methods import ClipNN, Slap
from slapjax.evaluators.records import Context, Embeddings, Records
from slapjax.sim import ground_truth as sim_ground_truth
from slapjax.sim import robot_views

# name: task seen
CELLS = {"novel_view_seen_task": True, "novel_view_unseen_task": False}
CELL_TITLES = {
    "novel_view_seen_task": "robot's view, seen task",
    "novel_view_unseen_task": "robot's view, unseen task",
}
SOURCES = ("rendered", "moving_frames", "none")
VIEWS_PER_KITCHEN = 8  # ten held-in kitchens: ~360 unseen-task and ~1400 seen-task pairs
VIEW_SEED = 0
MIN_DISTANCE = robot_views.MIN_DISTANCE
# (a, b) pairs of methods compared by the paired t-test, when both ran.
TESTS = (("clip_nn", "slap"), ("clip_nn", "slap_ev_frozen"), ("slap_ev_frozen", "slap"))
PLOT = "novel_views.png"
CACHE = "robot_views"  # the folder of rendered views inside the TFDS folder (`kitchen_views`)


@dataclasses.dataclass
class NovelViews:
    """The test set: its views and their (view, task) pairs with the true regions."""

    source: str  # one of SOURCES
    kitchens: list[str]  # the kitchens with views
    position: np.ndarray  # [V, 3] the views' egocentric origins (world)
    yaw: np.ndarray  # [V]
    kitchen: np.ndarray  # [V] str
    images: np.ndarray | None  # uint8 [V, S, S, 3] ("rendered"), else None
    rows: np.ndarray | None  # [V] record indices ("moving_frames"), else None
    view: np.ndarray  # [P] view of each pair
    task: np.ndarray  # [P] global task index (tasks.json)
    slot: np.ndarray | None  # [P] target slot of the record ("moving_frames")
    seen: np.ndarray  # [P] bool
    target_mu: np.ndarray  # [P, 3] the true region in the view's ego frame
    target_sigma: np.ndarray  # [P]
    skipped: list[str] = dataclasses.field(default_factory=list)  # kitchens without views, why

    @property
    def num_views(self) -> int:
        return len(self.position)


def _empty(source: str, skipped=()) -> NovelViews:
    z = np.zeros(0)
    return NovelViews(
        source, [], np.zeros((0, 3)), z, np.zeros(0, str), None, None,
        np.zeros(0, int), np.zeros(0, int), None, np.zeros(0, bool), np.zeros((0, 3)), z,
        list(skipped),
    )  # fmt: skip


def avoid_positions(records: Records, truth, kitchen: str) -> np.ndarray:
    """[M, 2] where the kitchen's demonstrators stood still: the dataset's still frames of its
    takes, the ground truth's standing spots of its takes and where they start."""
    rows = (records.meta["kitchen"] == kitchen) & np.asarray(records.meta["still"], bool)
    out = [np.asarray(records.meta["position"][rows], np.float64)[:, :2]]
    entry = truth.raw["kitchens"].get(kitchen, {})
    out.append(
        np.array(
            [s["spot"][:2] for take in entry.get("takes", {}).values() for s in take["stands"]],
            np.float64,
        ).reshape(-1, 2)
    )
    out.append(np.asarray(truth.kitchens[kitchen].start, np.float64).reshape(1, 2))
    return np.concatenate(out)


def cache_folder(data_dir: str) -> str:
    """Where rendered views are kept between evaluations: inside the TFDS folder."""
    return os.path.join(os.fspath(data_dir), CACHE)


def kitchen_views(
    records: Records,
    truth,
    key: str,
    *,
    views_per_kitchen: int = VIEWS_PER_KITCHEN,
    seed: int = VIEW_SEED,
    image_size: int | None = None,
    cache_dir: str | None = None,
) -> robot_views.RobotViews:
    """One kitchen's rendered views, read from `cache_dir` when rendered there before.

    The cache file's name holds a hash of everything the views depend on (the ground truth
    file, the kitchen, the seed, the count, the image size, the pose rules and the positions
    to avoid), so a changed input renders afresh. A cache folder that cannot be written is
    skipped. Raises robot_views.NoFreeFloor.
    """
    size = int(image_size or records.table["image_size"])
    avoid = avoid_positions(records, truth, key)
    h = hashlib.sha1()
    with open(truth.path, "rb") as f:
        h.update(hashlib.sha1(f.read()).digest())
    rule = (key, seed, views_per_kitchen, size, MIN_DISTANCE, robot_views.PITCH_RANGE)
    h.update(repr(rule).encode())
    h.update(np.ascontiguousarray(avoid, np.float64).tobytes())
    path = None
    if cache_dir:
        path = os.path.join(cache_dir, f"{key.replace('/', '_')}-{h.hexdigest()[:16]}.npz")
        if os.path.exists(path):
            with np.load(path) as z:
                return robot_views.RobotViews(key, z["T_world_rgb"], z["images"])
    views = robot_views.robot_views(
        truth.kitchens[key],
        views_per_kitchen,
        size,
        seed=seed,
        height=truth.heights[key],
        avoid_xy=avoid,
    )
    if path is not None:
        buf = io.BytesIO()
        np.savez(buf, T_world_rgb=views.T_world_rgb, images=views.images)
        try:
            files.atomic_write_bytes(path, buf.getvalue())
        except OSError:
            pass  # a read-only dataset: render again next time
    return views


def rendered_views(
    records: Records,
    test_rows: np.ndarray,
    truth,
    *,
    views_per_kitchen: int = VIEWS_PER_KITCHEN,
    seed: int = VIEW_SEED,
    image_size: int | None = None,
    cache_dir: str | None = None,
) -> NovelViews:
    """The "rendered" test set over the test kitchens the ground truth has (module docstring).

    `cache_dir`: where rendered views are kept (`kitchen_views`); None renders every time.
    """
    kitchens = sorted(set(records.meta["kitchen"][np.asarray(test_rows, bool)].tolist()))
    tasks = records.tasks
    parts, skipped = [], []
    for key in kitchens:
        if key not in truth.kitchens:
            skipped.append(f"{key}: not in the ground truth {truth.path}")
            continue
        mine = [t for t in tasks if t["kitchen"] == key]
        if not mine:
            skipped.append(f"{key}: no tasks")
            continue
        try:
            views = kitchen_views(
                records,
                truth,
                key,
                views_per_kitchen=views_per_kitchen,
                seed=seed,
                image_size=image_size,
                cache_dir=cache_dir,
            )
        except robot_views.NoFreeFloor as e:
            skipped.append(str(e))
            continue
        parts.append((key, views, mine))
    if not parts:
        return _empty("rendered", skipped)
    position, yaw, kitchen, images, view, task, seen, mu, sigma = ([] for _ in range(9))
    for key, views, mine in parts:
        origin, heading = geometry.ego_frame(views.T_world_rgb)
        first = sum(len(p) for p in position)
        position.append(origin)
        yaw.append(heading)
        kitchen += [key] * len(origin)
        images.append(views.images)
        means = np.array([t["mean"] for t in mine], np.float64)
        sigmas = np.array([t["sigma"] for t in mine], np.float64)
        for v in range(len(origin)):
            m, s = regions.region_to_ego(means, sigmas, origin[v], heading[v])
            view.append(np.full(len(mine), first + v))
            task.append([t["index"] for t in mine])
            seen.append([t["seen"] for t in mine])
            mu.append(m)
            sigma.append(s)
    cat = np.concatenate
    return NovelViews(
        "rendered",
        [p[0] for p in parts],
        cat(position),
        cat(yaw),
        np.array(kitchen),
        cat(images),
        None,
        cat(view),
        cat(task).astype(np.int64),
        None,
        cat(seen).astype(bool),
        cat(mu),
        cat(sigma),
        skipped,
    )


def moving_frames(records: Records, test_rows: np.ndarray) -> NovelViews:
    """The "moving_frames" test set: held-out test records whose frame is not still."""
    meta = records.meta
    rows = np.flatnonzero(
        np.asarray(test_rows, bool) & meta["heldout"] & ~np.asarray(meta["still"], bool)
    )
    if not len(rows):
        return _empty("none")
    mask = np.asarray(meta["task_mask"], bool)[rows]
    v, slot = np.nonzero(mask)
    r = rows[v]
    return NovelViews(
        "moving_frames",
        sorted(set(meta["kitchen"][rows].tolist())),
        np.asarray(meta["position"][rows], np.float64),
        np.asarray(meta["yaw"][rows], np.float64),
        meta["kitchen"][rows],
        None,
        rows,
        v,
        meta["task_index"][r, slot].astype(np.int64),
        slot,
        np.asarray(meta["task_seen"][r, slot], bool),
        np.asarray(meta["target_mean"][r, slot], np.float64),
        np.asarray(meta["target_sigma"][r, slot], np.float64),
    )


def view_set(records: Records, test_rows, ground_truth: str | None, **kw) -> NovelViews:
    """The test set from the ground truth at `ground_truth` if given, else the moving frames.

    The rendered views are kept in the dataset's folder (`cache_folder`) unless `cache_dir`
    says otherwise.
    """
    if ground_truth:
        kw.setdefault("cache_dir", cache_folder(records.data_dir))
        return rendered_views(records, test_rows, sim_ground_truth.load(ground_truth), **kw)
    return moving_frames(records, test_rows)


def prerender(data_dir: str, ground_truth: str, **kw) -> int:
    """Renders every kitchen's views of the dataset at `data_dir` into its cache folder, so
    that evaluations only read them (the synthetic data step calls this); returns how many."""
    records = Records.load(data_dir)
    truth = sim_ground_truth.load(ground_truth)
    views = rendered_views(
        records, np.ones(records.n, bool), truth, cache_dir=cache_folder(data_dir), **kw
    )
    return views.num_views


# =============================================================================
# Predictions and the cells
# =============================================================================


def predict(method, views: NovelViews, emb: Embeddings, records: Records, pred=None):
    """(mu [P, 3], sigma [P]) of a method on every pair, in the views' ego frames.

    `pred`: the method's Table I `Prediction` over the records; the "moving_frames" pairs
    are records' pairs, read from it.
    """
    if not len(views.view):
        return np.zeros((0, 3)), np.zeros(0)
    if views.source == "moving_frames":
        r = views.rows[views.view]
        return pred.mu[r, views.slot], pred.sigma[r, views.slot]
    if isinstance(method, Slap):
        run = method.run
        e_img = emb.embed_images(run.params["clip"], run.clip_config, views.images)
        e_txt = emb.texts(
            run.params["clip"], run.clip_config, [t["description"] for t in records.tasks]
        )
        return run.pairs(e_img[views.view], e_txt[views.task])
    if isinstance(method, ClipNN):
        world, sigma = method.task_regions(emb, records)
        return tuple(
            np.asarray(a)
            for a in regions.region_to_ego(
                world[views.task],
                sigma[views.task],
                views.position[views.view],
                views.yaw[views.view],
            )
        )
    raise TypeError(f"no novel-view prediction for {type(method).__name__}")


def errors(views: NovelViews, preds: dict) -> dict:
    """{method: d_F [P]} between each method's (mu, sigma) and the true regions."""
    return {
        k: regions.frechet_distance_np(mu, sigma, views.target_mu, views.target_sigma)
        for k, (mu, sigma) in preds.items()
    }


def cells(views: NovelViews, errs: dict) -> dict:
    """report.json's `localization.novel_view` (the cells' summaries go to `cells` too)."""
    out = {
        "source": views.source,
        "views": views.num_views,
        "kitchens": views.kitchens,
        "skipped_kitchens": views.skipped,
        "cells": {},
        "tests": {},
    }
    if views.source == "rendered":
        out.update(
            views_per_kitchen=views.num_views // max(1, len(views.kitchens)),
            seed=VIEW_SEED,
            min_distance=MIN_DISTANCE,
            pitch_range=list(robot_views.PITCH_RANGE),
        )
    for cell, seen in CELLS.items():
        m = views.seen == seen
        out["cells"][cell] = {k: common.summary(e[m]) for k, e in errs.items()}
        per_task = {k: common.per_task_means(e, m, views.task) for k, e in errs.items()}
        out["tests"][cell] = {
            f"{a}_vs_{b}": common.paired_test(per_task[a][1], per_task[b][1])
            for a, b in TESTS
            if a in per_task and b in per_task
        }
    return out


# =============================================================================
# The report's part (inside the localization section)
# =============================================================================


def compute(ctx: Context) -> dict:
    """`localization.novel_view` of the report; leaves the views and errors in ctx.cache."""
    from slapjax.evaluators.maps import default_ground_truth

    path = ctx.ground_truth or default_ground_truth(ctx.config)
    views = view_set(ctx.records, ctx.test_rows, path if path and os.path.exists(path) else None)
    if views.source == "rendered":
        ctx.say(f"novel views: {views.num_views} rendered in {len(views.kitchens)} kitchens")
    preds = {
        k: predict(m, views, ctx.emb, ctx.records, ctx.preds.get(k))
        for k, m in ctx.methods.items()
        if k in ("slap", "slap_ev_frozen", "clip_nn")
    }
    errs = errors(views, preds)
    ctx.cache["novel_views"] = (views, errs)
    return cells(views, errs)


def draw(views: NovelViews, path: str, k: int = 12) -> None:
    """A contact sheet of up to k rendered views, spread over the kitchens."""
    plt = common.pyplot()
    # The first view of each kitchen, then the second, ...
    rank = np.zeros(views.num_views, int)
    for key in set(views.kitchen.tolist()):
        mine = np.flatnonzero(views.kitchen == key)
        rank[mine] = np.arange(len(mine))
    chosen = np.lexsort((np.arange(views.num_views), rank))[:k]
    cols = min(6, len(chosen))
    rows = -(-len(chosen) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(1.8 * cols, 2.0 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, v in zip(axes.ravel(), chosen, strict=False):
        ax.imshow(views.images[v])
        x, y = views.position[v][:2]
        ax.set_title(f"{views.kitchen[v]}\n({x:.1f}, {y:.1f}) m", fontsize=7)
    fig.suptitle("Robot views of the novel-view cells (rendered)", fontsize=9)
    common.save_figure(fig, path)
    plt.close(fig)


def plot(ctx: Context) -> dict:
    views, _ = ctx.cache.get("novel_views", (None, None))
    if views is None or views.images is None or not views.num_views:
        return {}
    draw(views, os.path.join(ctx.workdir, PLOT))
    return {"novel_views": PLOT}


SOURCE_WORDS = {
    "rendered": "robot views rendered by the synthetic kitchens' renderer",
    "moving_frames": "the held-out frames in which the demonstrator was moving (`still` false)",
    "none": "none: the dataset has no renderer and no moving frames (prepare --images all "
    "gives them)",
}


def markdown(nv: dict) -> list[str]:
    text = f"Source: {SOURCE_WORDS[nv['source']]}."
    if nv["source"] == "rendered":
        text += (
            f" {nv['views']} views, {nv['views_per_kitchen']} per kitchen in "
            f"{len(nv['kitchens'])} kitchens (seed {nv['seed']}): anywhere on the free floor at "
            f"least {nv['min_distance']:g} m from every still position of the demonstrations, "
            "any heading, at head height, pitched down "
            f"{nv['pitch_range'][0]:.2f}-{nv['pitch_range'][1]:.2f} rad; every task of the "
            "kitchen is a target. CLIP-NN is given each view's true pose to move its "
            "prediction into the view's frame; SLAP sees only the image."
        )
    if nv["source"] == "moving_frames":
        text += f" {nv['views']} frames of {len(nv['kitchens'])} kitchens."
    for line in nv.get("skipped_kitchens", []):
        text += f" Skipped {line}."
    out = ["### Views a robot has", "", text, ""]
    rows = []
    for cell, tests in nv["tests"].items():
        for key, t in tests.items():
            a, b = key.split("_vs_")
            rows.append(
                [
                    CELL_TITLES[cell],
                    f"{common.METHOD_LABELS[a]} vs {common.METHOD_LABELS[b]}",
                    f"{t['mean_a']:.3f} vs {t['mean_b']:.3f}" if t["n"] else "—",
                    f"t({t['dof']}) = {t['t']:.3f}" if t.get("t") is not None else "—",
                    common.fmt_p(t.get("p")),
                ]
            )
    if rows:
        out += [
            "Paired t-tests across the tasks of each cell (each task's d_F averaged over its "
            "views; scipy.stats.ttest_rel, two-sided):",
            "",
            common.markdown_table(["cell", "comparison", "mean d_F (m)", "t", "p"], rows),
            "",
        ]
    return out
