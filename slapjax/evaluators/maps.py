"""Maps: the predictions of a few images drawn over the kitchen, seen from above.

One map for the first test take (SLAP vs CLIP-NN) and, with fine-tuning runs,
one for the first demonstration (the base run vs its fine-tunings). Each map
has up to three panels, one camera each: the query image above, and below
the kitchen (from the synthetic ground truth when there is one), the take's
path, the camera and per task the true region and the predictions. A
mixture run's (model.modes > 1) predictions are drawn mode by mode, each a
disc as opaque as it is heavy and labelled with its weight, and a task done
in more than one place shows its true modes too; `modes_map` draws the
modes section's map. Maps add no numbers to the report; they show what the
tables measure.
"""

from __future__ import annotations

import os

import numpy as np

from slapjax import geometry, input_pipeline
from slapjax.evaluators import common
from slapjax.evaluators.common import METHOD_LABELS
from slapjax.evaluators.finetune import POOLED
from slapjax.evaluators.methods import Slap
from slapjax.evaluators.records import Context, Records
from slapjax.sim import draw as sim_draw
from slapjax.sim import ground_truth as sim_ground_truth

# Line style per method: the truth solid, the predictions dashed or dotted.
STYLES = {
    "truth": "-",
    "slap": "--",
    "clip_nn": ":",
    "base": "-.",
    "head": ":",
    "all": "--",
    "slap_modes": "-.",
}
MARKERS = {"truth": "o", "slap": "x", "clip_nn": "+", "slap_modes": "*"}


def default_ground_truth(config) -> str | None:
    """synth_ground_truth.json beside the run's synthetic data, if there is one."""
    candidates = []
    if "synthetic" in config:
        candidates.append(os.path.join(config.synthetic.root, "egoexo"))
    data_dir = config.data.dir.rstrip("/")
    candidates += [os.path.join(os.path.dirname(data_dir), "egoexo"), config.data.egoexo_root]
    for c in candidates:
        if c and os.path.exists(os.path.join(c, sim_ground_truth.FILE)):
            return os.path.join(c, sim_ground_truth.FILE)
    return None


def _spread_out(positions, first: int, k: int, chosen=()) -> list[int]:
    """Greedy farthest-point choice of k indices into positions, starting from `first`."""
    chosen = list(chosen) or [first]
    while len(chosen) < min(k, len(positions)):
        d = np.min(
            np.linalg.norm(positions[:, None, :2] - positions[chosen][None, :, :2], axis=-1), 1
        )
        chosen.append(int(np.argmax(d)))
    return chosen


def pick_map_examples(records: Records, take: str, k: int = 3, min_apart: float = 0.5):
    """Up to k images of `take` and up to 3 of its tasks (unseen first) for the map.

    Held-out images first, chosen far apart; a held-out block often stands at
    one station, so when they are within `min_apart` metres of each other the
    other panels come from the rest of the take, again far apart.
    """
    take_rows = np.flatnonzero(records.rows(takes=[take]))
    take_rows = take_rows[np.argsort(records.meta["frame_index"][take_rows])]
    pos = records.meta["position"][take_rows]
    held = np.flatnonzero(records.meta["heldout"][take_rows])
    start = int(held[0]) if len(held) else 0
    if len(held):
        picked = [int(held[i]) for i in _spread_out(pos[held], 0, k)]
        spread = np.linalg.norm(pos[picked][:, None, :2] - pos[picked][None, :, :2], axis=-1)
        if spread.max() < min_apart:
            picked = picked[:1]
    else:
        picked = [start]
    picked = _spread_out(pos, picked[0], k, chosen=picked)
    rows = take_rows[picked]
    r0 = rows[0]
    real = np.flatnonzero(records.meta["task_mask"][r0])
    seen = records.meta["task_seen"][r0, real]
    slots = [*real[~seen], *real[seen]][:3]
    return rows, slots


def thumbnails(records: Records, rows) -> list:
    source = input_pipeline.data_source(records.data_dir)
    return [np.asarray(source[int(r)]["image"]) for r in rows]


def map_panels(
    records: Records, preds: dict, take: str, rows, slots, thumbs, demo: bool = False
) -> list[dict]:
    """Panels for `draw`: the given records (cameras) and target slots (tasks).

    `demo`: the take is a fine-tuning demonstration, trained on every image.
    """
    panels = []
    for r, thumb in zip(rows, thumbs, strict=True):
        o, yaw = records.meta["position"][r], records.meta["yaw"][r]
        tasks = []
        for t in slots:
            g = int(records.meta["task_index"][r, t])
            task = records.tasks[g]
            truth = (np.asarray(task["mean"]), task["sigma"])
            pred = {}
            for name, p in preds.items():
                mu = p.mu[r, t]
                pred[name] = (geometry.ego_to_world(mu, o, yaw), p.sigma[r, t])
                if p.weights is not None:  # a mixture run: every mode beside its moments
                    pred[name] += (
                        world_modes(p.weights[r, t], p.mode_mu[r, t], p.mode_sigma[r, t], o, yaw),
                    )
            split = "seen" if task["seen"] else "unseen"
            entry = {"label": f"[{split}] {task['description']}", "truth": truth, "pred": pred}
            if len(task.get("modes", ())) > 1:  # a task done in more than one place
                entry["truth_modes"] = [
                    (m["weight"], np.asarray(m["mean"]), m["sigma"]) for m in task["modes"]
                ]
            tasks.append(entry)
        frame = int(records.meta["frame_index"][r])
        held = "held-out" if records.meta["heldout"][r] else "seen"
        held = "demo" if demo else held
        panels.append(
            {
                "origin": o,
                "yaw": yaw,
                "thumb": thumb,
                "tasks": tasks,
                "title": f"{take} frame {frame} ({held} image)",
            }
        )
    return panels


def world_modes(weights, mu_ego, sigma, origin, yaw, min_weight: float = 0.01) -> list:
    """[(weight, mean_world [3], sigma)] of one pair's predicted modes, lighter ones left out."""
    keep = np.isfinite(weights) & (weights >= min_weight)
    mu = geometry.ego_to_world(mu_ego, origin, yaw)
    return [(float(weights[k]), mu[k], float(sigma[k])) for k in np.flatnonzero(keep)]


def _draw_modes(ax, modes, colour, style: str, filled: bool) -> None:
    """Every mode as a disc of radius sigma, more opaque the heavier, labelled with its weight."""
    from matplotlib.patches import Circle

    for w, mu, sigma in modes:
        radius = max(float(sigma), 0.03)
        if filled:
            ax.add_patch(Circle(mu[:2], radius, color=colour, alpha=0.1 + 0.5 * w, lw=0))
        ax.add_patch(Circle(mu[:2], radius, fill=False, color=colour, ls=style, lw=0.6 + 2 * w))
        ax.text(
            mu[0] + radius,
            mu[1] + radius,
            f"{w:.2f}",
            color=colour,
            fontsize=7,
            ha="left",
            va="bottom",
            fontweight="bold" if filled else "normal",
        )


def draw(
    path: str, title: str, kitchen, trajectory, panels: list[dict], labels: dict | None = None
) -> None:
    """Top-down map: the kitchen (a world.Kitchen, or None), the take's path, and the panels.

    panels: [{"origin", "yaw", "thumb" (uint8 image or None), "tasks": [{"label",
    "truth": (mu_world, sigma), "pred": {method: (mu_world, sigma)}}]}]. A mixture
    prediction is (mu_world, sigma, [(weight, mu_world, sigma), ...]): its modes are
    drawn as discs by weight and its moments as a marker; a task's optional
    "truth_modes" (same list) are drawn as thin circles with their weights.
    `labels`: legend names of methods (default: common.METHOD_LABELS).
    """
    from matplotlib.patches import Circle

    plt = common.pyplot()
    fig, axes = plt.subplots(
        2,
        len(panels),
        figsize=(5.2 * len(panels), 6.4),
        squeeze=False,
        gridspec_kw={"height_ratios": [1, 2.6], "hspace": 0.08},
    )
    for thumb_ax, panel in zip(axes[0], panels, strict=True):
        # The query image itself, above its map.
        thumb_ax.axis("off")
        if panel.get("thumb") is not None:
            thumb_ax.imshow(panel["thumb"])
        thumb_ax.set_title(panel.get("title", ""), fontsize=9)
    task_colours = plt.get_cmap("tab10")
    for ax, panel in zip(axes[1], panels, strict=True):
        if kitchen is not None:
            sim_draw.draw_kitchen(ax, kitchen, label_size=7)
        ax.plot(trajectory[:, 0], trajectory[:, 1], ".", color="0.75", ms=2, zorder=1)
        o, yaw = np.asarray(panel["origin"]), float(panel["yaw"])
        ax.plot(o[0], o[1], "k^", ms=8, zorder=5)
        ax.arrow(o[0], o[1], 0.5 * np.cos(yaw), 0.5 * np.sin(yaw), width=0.02, color="k", zorder=5)
        for j, task in enumerate(panel["tasks"]):
            c = task_colours(j % 10)
            if task.get("truth_modes"):
                _draw_modes(ax, task["truth_modes"], c, "-", filled=False)
            for method, (mu, sigma, *modes) in [("truth", task["truth"]), *task["pred"].items()]:
                if not np.all(np.isfinite(mu)):
                    continue
                style = STYLES.get(method, "-")
                if modes:
                    _draw_modes(ax, modes[0], c, style, filled=True)
                    ax.plot(mu[0], mu[1], MARKERS.get(method, "x"), color=c, ms=6)
                    continue
                radius = max(float(sigma), 0.03)
                ax.add_patch(Circle(mu[:2], radius, fill=False, color=c, ls=style, lw=1.8))
                ax.plot(mu[0], mu[1], MARKERS.get(method, "x"), color=c, ms=6)
                if method != "truth":
                    # The error itself: true centre to predicted centre.
                    t_mu = task["truth"][0]
                    ax.plot([t_mu[0], mu[0]], [t_mu[1], mu[1]], style, color=c, lw=0.8, alpha=0.7)
            ax.plot([], [], "-", color=c, label=task["label"][:56])
        for method in ["truth", *panel["tasks"][0]["pred"]] if panel["tasks"] else []:
            name = {**METHOD_LABELS, **(labels or {}), "truth": "true region"}.get(method, method)
            ax.plot([], [], STYLES.get(method, "-"), color="k", label=name)
        if any(len(p) > 2 for task in panel["tasks"] for p in task["pred"].values()):
            ax.plot([], [], "o", color="k", alpha=0.4, label="predicted mode (label: its weight)")
        ax.set_aspect("equal")
        ax.autoscale_view()
        ax.set_xlabel("x (m, world)")
        ax.set_ylabel("y (m, world)")
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), frameon=False)
    fig.suptitle(title, fontsize=11)
    common.save_figure(fig, path)


# =============================================================================
# The report's section
# =============================================================================


def compute(ctx: Context, report: dict) -> dict:
    """The ground truth the maps draw the kitchens from (None: none found)."""
    path = ctx.ground_truth or default_ground_truth(ctx.config)
    return {"ground_truth": path if path and os.path.exists(path) else None}


def plot(ctx: Context, report: dict) -> dict:
    records, run = ctx.records, ctx.methods["slap"]
    gt = sim_ground_truth.load(report["ground_truth"]) if report["ground_truth"] else None
    maps = []
    test_takes = sorted(set(records.meta["take_name"][ctx.test_rows].tolist()))
    ft_takes = [t for t in report["finetune"] if t != POOLED]
    for take, kind in [(test_takes[0], "test")] + ([(ft_takes[0], "ft")] if ft_takes else []):
        kitchen = str(records.meta["kitchen"][records.rows(takes=[take])][0])
        rows, slots = pick_map_examples(records, take)
        if kind == "test":
            shown = {k: ctx.preds[k] for k in ("slap", "clip_nn")}
            what = "SLAP vs CLIP-NN"
        else:
            in_kitchen = records.rows(kitchens=[kitchen])
            shown = {"base": run.grid(ctx.emb, records, in_kitchen)}
            for k, wd in report["finetune"][take]["runs"].items():
                shown[k] = Slap.load(wd).grid(ctx.emb, records, in_kitchen)
            what = "base vs fine-tuned on this take"
        traj = records.meta["position"][records.rows(takes=[take])]
        panels = map_panels(
            records, shown, take, rows, slots, thumbnails(records, rows), demo=kind == "ft"
        )
        name = f"map_{kind}_{take}.png".replace("/", "_")
        kitchen_gt = gt.kitchens.get(kitchen) if gt else None
        draw(os.path.join(ctx.workdir, name), f"{kitchen}: {what}", kitchen_gt, traj, panels)
        maps.append({"file": name, "kitchen": kitchen, "take": take, "kind": kind})
    return {"maps": maps}


def modes_map(ctx: Context, preds: dict, entry: dict) -> dict | None:
    """The map of the test take with the most multi-mode tasks: K = 1 against the mixture.

    `preds`: {"slap": ..., "slap_modes": ...} (the modes section's); `entry`: its report
    entry. None when no test take has a task with more than one true mode.
    """
    records = ctx.records
    multi = (records.mode_counts() > 1) & records.meta["task_mask"] & ctx.test_rows[:, None]
    if not multi.any():
        return None
    per_take: dict[str, set] = {}
    for r, t in zip(*np.nonzero(multi), strict=True):
        per_take.setdefault(str(records.meta["take_name"][r]), set()).add(
            int(records.meta["task_index"][r, t])
        )
    take = max(sorted(per_take), key=lambda k: len(per_take[k]))
    rows, _ = pick_map_examples(records, take)
    slots = [int(t) for t in np.flatnonzero(multi[rows[0]])][:3]
    kitchen = str(records.meta["kitchen"][rows[0]])
    gt = sim_ground_truth.load(entry["ground_truth"]) if entry.get("ground_truth") else None
    panels = map_panels(records, preds, take, rows, slots, thumbnails(records, rows))
    traj = records.meta["position"][records.rows(takes=[take])]
    name = f"map_modes_{take}.png".replace("/", "_")
    kitchen_gt = gt.kitchens.get(kitchen) if gt else None
    what = " vs ".join(entry["runs"][k]["label"] for k in preds)
    draw(
        os.path.join(ctx.workdir, name),
        f"{kitchen}: tasks done in more than one place, {what}",
        kitchen_gt,
        traj,
        panels,
        labels={k: entry["runs"][k]["label"] for k in preds},
    )
    return {"file": name, "kitchen": kitchen, "take": take}


def markdown(r: dict) -> list[str]:
    out = [
        "## Maps",
        "",
        "Top-down world view: stations (synthetic ground truth, when known), the take's path "
        "(grey), the camera (triangle and heading), and per task the true region (solid "
        "circle of radius σ) and the predictions (dashed/dotted).",
        "",
    ]
    if r.get("modes", {}).get("runs", {}).get("slap", {}).get("modes", 1) > 1:
        out += ["The run is a mixture: each predicted mode is a disc labelled with its weight.", ""]
    for m in r["plots"]["maps"]:
        out += [f"![{m['take']}]({m['file']})", ""]
    if not r.get("ground_truth"):
        out += ["(No synthetic ground truth for this dataset: maps without stations.)", ""]
    return out
