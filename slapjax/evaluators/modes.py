"""Tasks done in more than one place: the unimodal SLAP (K = 1) against a mixture SLAP (K > 1).

The true region of a pair is a mixture (the dataset's `target_modes`; one mode
for datasets without them). The pairs are those of the three cells of Table I
(`common.CELLS`) over the test records; a pair is *multi-mode* when its task
has more than one true mode, *single-mode* otherwise. On the multi-mode pairs,
for the evaluated run ("slap") and the mixture run given as `--modes`
("slap_modes"):

* MW2: the mixture Wasserstein distance between the predicted and the true
  mixture (`regions.mixture_wasserstein_np`; a K = 1 prediction is a mixture
  of one).
* coverage: for every true mode, the ground-plane distance from its mean to
  the nearest predicted mode mean of weight >= MIN_WEIGHT (the heaviest mode
  always counts); mean over true modes, and the share within COVER_RADIUS.
* dead mean: the point a robot would be sent to, the heaviest predicted
  mode's mean (K = 1: the region's mean), lies more than max(DEAD_SIGMAS true
  sigmas, DEAD_FLOOR) (ground plane) from every true mode's mean, or, with the synthetic
  ground truth, inside an obstacle of the kitchen (a box one walks into, or
  outside the room: `sim.world.Kitchen.occupancy`) once moved into the world
  frame with the record's position and yaw. `dead_moment_mean` applies the
  same rule to the mixture's moment-matched mean (`Run.pairs`), which lies
  between the modes as K = 1's mean does; for K = 1 the two are one.
  The floor: fitted regions are tight (sigma of a few centimetres in the
  synthetic kitchens), so 2 sigma alone calls every prediction more than about
  6 cm off dead, and both models measured 100%; DEAD_FLOOR is navigation's
  success radius (about a robot's radius). `dead_far_2sigma` keeps the rule
  without the floor.
* modes used: how many predicted modes carry weight >= MIN_WEIGHT, a histogram per cell
  (`modes_used`: {"1": pairs, "2": pairs, ...} up to the run's K) and the share of pairs
  whose second-heaviest mode does (`second_mode_share`), so that a mixture collapsed to one
  Gaussian shows (issue 26: all of the demo's K = 3 predictions once had exactly one).

K = 3 against K = 1: a paired two-sided t-test over tasks (each task's MW2 and dead-mean
rates averaged over its multi-mode pairs in the three cells; scipy.stats.ttest_rel), and
the same test within each cell (`cell_tests`). On the single-mode pairs the section
repeats the cells of Table I (d_F of the one predicted region) for both runs, the
relative change and Table I's paired t-test over unseen tasks, to show what the mixture
costs there (the check: the mean d_F of the first cell no more than 5% above K = 1's,
`within_5_percent`; and of every cell, `within_5_percent_every_cell`).
"""

from __future__ import annotations

import os

import numpy as np

from slapjax import geometry, regions
from slapjax.evaluators import common, maps
from slapjax.evaluators.common import CELL_TITLES, fmt_stat
from slapjax.evaluators.methods import Prediction, Slap, d_f
from slapjax.evaluators.records import Context, Records
from slapjax.sim import ground_truth as sim_ground_truth
from slapjax.sim import world

PLOT = "modes.png"
MIN_WEIGHT = 0.2  # a predicted mode counts for coverage from this weight on
COVER_RADIUS = 0.5  # m: a true mode is covered when a predicted mode mean is this close
DEAD_SIGMAS = 2.0  # a mean further than this many true sigmas from every true mode is dead
DEAD_FLOOR = 0.3  # m: ... and further than this (the navigation success radius)
MAX_CHANGE = 0.05  # the single-mode check: K > 1 may cost at most this share of d_F
METHODS = ("slap", "slap_modes")  # the evaluated run, the mixture run
MAIN = "unseen_image_unseen_task"
# Per-task values (report key: pair_metrics field) that the paired t-test compares.
PER_TASK = {"mw2": "mw2", "dead_mean": "dead", "dead_moment_mean": "dead_moments"}

# =============================================================================
# Metrics over P pairs (numpy; true modes [P, Kt], predicted modes [P, Kp])
# =============================================================================


def coverage(pred_w, pred_mu, true_mu, true_mask, min_weight: float = MIN_WEIGHT):
    """[P, Kt] ground-plane distance from each true mode to the nearest predicted mode.

    Predicted modes count from weight `min_weight` on; the heaviest one always
    does. NaN for padding true modes (`true_mask` False).
    """
    pred_w = np.asarray(pred_w, np.float64)
    d = np.linalg.norm(
        np.asarray(true_mu, np.float64)[:, :, None, :2]
        - np.asarray(pred_mu, np.float64)[:, None, :, :2],
        axis=-1,
    )
    counts = (pred_w >= min_weight) | (pred_w == pred_w.max(-1, keepdims=True))
    d = np.where(counts[:, None, :], d, np.inf).min(-1)
    return np.where(np.asarray(true_mask, bool), d, np.nan)


def far_from_every_mode(
    mean, true_mu, true_sigma, true_mask, sigmas: float = DEAD_SIGMAS, floor: float = 0.0
):
    """[P] bool: the mean lies more than max(`sigmas` sigma, `floor`) (ground plane) from
    every true mode."""
    d = np.linalg.norm(
        np.asarray(mean, np.float64)[:, None, :2] - np.asarray(true_mu, np.float64)[..., :2],
        axis=-1,
    )
    radius = np.maximum(sigmas * np.asarray(true_sigma, np.float64), floor)
    near = (d <= radius) & np.asarray(true_mask, bool)
    return ~near.any(-1)


def in_obstacle(points_world, free, resolution: float) -> np.ndarray:
    """[P] bool: the points' ground-plane positions fall in an occupied cell or outside the room.

    `free` is `Kitchen.occupancy(resolution)` ([ny, nx], cell (j, i) covers
    [i r, (i + 1) r) x [j r, (j + 1) r)).
    """
    p = np.asarray(points_world, np.float64)
    i = np.floor(p[:, 0] / resolution).astype(np.int64)
    j = np.floor(p[:, 1] / resolution).astype(np.int64)
    inside = (i >= 0) & (j >= 0) & (i < free.shape[1]) & (j < free.shape[0])
    out = np.ones(len(p), bool)
    out[inside] = ~free[j[inside], i[inside]]
    return out


def pair_metrics(pred: Prediction, records: Records, ri, ti, obstacles=None) -> dict:
    """Per-pair arrays of every multi-mode metric for pairs (ri, ti).

    `obstacles`: {kitchen: (free grid, resolution)} of the synthetic ground
    truth (None: no obstacle check).
    """
    tw, tmu, tsig, tmask = (a[ri, ti] for a in records.true_modes())
    pw, pmu, psig = (np.asarray(a, np.float64)[ri, ti] for a in pred.modes())
    checked = np.zeros(len(ri), bool)
    kitchens = records.meta["kitchen"][ri]
    for kitchen in obstacles or {}:
        checked |= kitchens == kitchen

    def dead(point) -> tuple[np.ndarray, np.ndarray]:
        """(far from every true mode, in an obstacle) of one predicted point per pair."""
        obstacle = np.zeros(len(ri), bool)
        world = geometry.ego_to_world(point, records.meta["position"][ri], records.meta["yaw"][ri])
        for kitchen, (free, resolution) in (obstacles or {}).items():
            k = kitchens == kitchen
            obstacle[k] = in_obstacle(world[k], free, resolution)
        return far_from_every_mode(point, tmu, tsig, tmask, floor=DEAD_FLOOR), obstacle

    # Where a robot would be sent (the heaviest mode; K = 1: the mean) and the moments' mean.
    heaviest = pmu[np.arange(len(ri)), np.argmax(pw, axis=-1)]
    far, obstacle = dead(heaviest)
    far_m, obstacle_m = dead(np.asarray(pred.mu, np.float64)[ri, ti])
    return {
        "mw2": regions.mixture_wasserstein_np(pw, pmu, psig, tw, tmu, tsig),
        "coverage": coverage(pw, pmu, tmu, tmask),
        "far": far,
        "far_2sigma": far_from_every_mode(heaviest, tmu, tsig, tmask),
        "obstacle": obstacle,
        "dead": far | obstacle,
        "dead_moments": far_m | obstacle_m,
        "checked": checked,
        "modes_used": np.sum(pw >= MIN_WEIGHT, axis=-1),
        "modes": np.full(len(ri), pw.shape[-1]),
    }


def rate(flags) -> float:
    """The share of True in `flags` (NaN when empty)."""
    return float(np.mean(flags)) if len(flags) else float("nan")


def modes_used(counts, k: int) -> dict:
    """{"0": pairs, "1": pairs, ..., "k": pairs}: how many pairs have each number of predicted
    modes of weight >= MIN_WEIGHT ("0" only where K > 1 / MIN_WEIGHT allows none)."""
    counts = np.asarray(counts, np.int64)
    low = 0 if k * MIN_WEIGHT > 1 or np.any(counts == 0) else 1
    return {str(n): int(np.sum(counts == n)) for n in range(low, k + 1)}


def summarise(m: dict, keep) -> dict:
    """The report's numbers over the pairs `keep` [P] bool of `pair_metrics` output."""
    cov = m["coverage"][keep]
    cov = cov[np.isfinite(cov)]
    checked = m["checked"][keep]
    used = m["modes_used"][keep]
    return {
        "modes_used": modes_used(used, int(m["modes"][0]) if len(m["modes"]) else 1),
        "second_mode_share": rate(used >= 2),
        "pairs": int(keep.sum()),
        "mw2": common.summary(m["mw2"][keep]),
        "coverage": common.summary(cov),
        "covered_share": float(np.mean(cov <= COVER_RADIUS)) if len(cov) else float("nan"),
        "dead_mean": rate(m["dead"][keep]),
        "dead_far": rate(m["far"][keep]),
        "dead_far_2sigma": rate(m["far_2sigma"][keep]),
        "dead_in_obstacle": rate(m["obstacle"][keep][checked]),
        "dead_moment_mean": rate(m["dead_moments"][keep]),
        "obstacle_checked_pairs": int(checked.sum()),
    }


def per_task(values, tasks) -> tuple[np.ndarray, np.ndarray]:
    """(task ids sorted, mean of `values` [P] over each task's pairs)."""
    ids = np.unique(tasks)
    v = np.asarray(values, np.float64)
    return ids, np.array([v[tasks == t].mean() for t in ids]) if len(ids) else np.zeros(0)


# =============================================================================
# The comparison
# =============================================================================


def load_obstacles(path: str | None, kitchens) -> dict:
    """{kitchen: (free grid, resolution)} of the ground truth's kitchens among `kitchens`."""
    if not path:
        return {}
    gt = sim_ground_truth.load(path)
    r = world.GRID_RESOLUTION
    return {k: (gt.kitchens[k].occupancy(r), r) for k in sorted(set(kitchens)) if k in gt.kitchens}


def compare(records: Records, preds: dict, test_rows, obstacles=None) -> dict:
    """The section's report entry, but for its runs and rules.

    `preds`: {method: Prediction over the test records}, the methods of METHODS present.
    """
    cells = common.cell_masks(
        records.meta["heldout"],
        records.meta["task_seen"],
        records.meta["task_mask"],
        test_rows,
        records.meta["still"],
    )
    test = np.any(list(cells.values()), axis=0)
    counts = records.mode_counts()
    names = [k for k in METHODS if k in preds]
    out = {"dataset_has_modes": records.has_modes}

    # --- multi-mode pairs -----------------------------------------------------------
    ri, ti = np.nonzero(test & (counts > 1))
    tasks = records.meta["task_index"][ri, ti]
    multi = {"pairs": int(len(ri)), "tasks": int(len(np.unique(tasks)))}
    if len(ri):
        multi.update(cells={}, all={}, per_task={}, tests={})
        cell_tasks = {}
        for name in names:
            m = pair_metrics(preds[name], records, ri, ti, obstacles)
            every = np.ones(len(ri), bool)
            multi["all"][name] = summarise(m, every)
            for cell, mask in cells.items():
                multi["cells"].setdefault(cell, {})[name] = summarise(m, mask[ri, ti])
                keep = mask[ri, ti]
                cell_tasks.setdefault(cell, {})[name] = {
                    key: per_task(m[field][keep], tasks[keep])[1] for key, field in PER_TASK.items()
                }
            ids = per_task(m["mw2"], tasks)[0]
            multi["per_task"][name] = {"tasks": ids.tolist()} | {
                key: per_task(m[field], tasks)[1].tolist() for key, field in PER_TASK.items()
            }
        if len(names) == 2:
            a, b = (multi["per_task"][k] for k in names)
            multi["tests"] = {key: common.paired_test(a[key], b[key]) for key in PER_TASK}
            # Within each cell: the tasks with multi-mode pairs there, the same pairs for both.
            multi["cell_tests"] = {
                cell: {
                    key: common.paired_test(per[names[0]][key], per[names[1]][key])
                    for key in PER_TASK
                }
                for cell, per in cell_tasks.items()
            }
    out["multi_mode"] = multi

    # --- single-mode pairs: Table I's cells ---------------------------------------------
    single_cells = {cell: mask & (counts == 1) for cell, mask in cells.items()}
    single = {
        "pairs": int(sum(m.sum() for m in single_cells.values())),
        "cells": {},
        "relative_change": {},
    }
    errors = {name: d_f(preds[name], records) for name in names}
    for cell, mask in single_cells.items():
        single["cells"][cell] = {name: common.summary(e[mask]) for name, e in errors.items()}
        if len(names) == 2:
            s1, s2 = (single["cells"][cell][k] for k in names)
            change = s2["mean"] / s1["mean"] - 1.0 if s1["n"] and s1["mean"] > 0 else np.nan
            single["relative_change"][cell] = float(change)
    if len(names) == 2:
        per = [
            common.per_task_means(errors[k], single_cells[MAIN], records.meta["task_index"])[1]
            for k in names
        ]
        single["test"] = common.paired_test(*per)
        change = single["relative_change"][MAIN]
        single["within_5_percent"] = bool(np.isfinite(change) and change <= MAX_CHANGE)
        # The issue's goal is every cell; the seen tasks' cell is where a cost shows first.
        single["within_5_percent_every_cell"] = all(
            bool(np.isfinite(c) and c <= MAX_CHANGE) for c in single["relative_change"].values()
        )
    out["single_mode"] = single
    return out


# =============================================================================
# The report's section
# =============================================================================


def labels(runs: dict) -> dict:
    """{method: "SLAP (K=k)"}, the --modes run marked when both runs have the same K."""
    out = {name: f"SLAP (K={r['modes']})" for name, r in runs.items()}
    if len(set(out.values())) < len(out):
        out["slap_modes"] += " (--modes)"
    return out


def compute(ctx: Context, report: dict) -> dict:
    slap = ctx.methods["slap"]
    runs = {"slap": {"run": ctx.workdir, "modes": slap.modes}}
    preds = {"slap": ctx.preds["slap"]}
    if ctx.modes_dir:
        ctx.say(f"mixture SLAP ({ctx.modes_dir})")
        mixture = Slap.load(ctx.modes_dir)
        runs["slap_modes"] = {"run": os.path.abspath(ctx.modes_dir), "modes": mixture.modes}
        preds["slap_modes"] = mixture.grid(ctx.emb, ctx.records, ctx.test_rows)
    counts = ctx.records.mode_counts()
    if not ctx.modes_dir and not (counts[ctx.test_rows] > 1).any():
        return {
            "modes": {
                "runs": runs,
                "skipped": "no mixture run (--modes) and no test pair whose task has more "
                "than one true mode"
                + ("" if ctx.records.has_modes else " (the dataset has no target_modes)"),
            }
        }
    ctx.say("modes: tasks done in more than one place")
    gt = ctx.ground_truth or maps.default_ground_truth(ctx.config)
    gt = gt if gt and os.path.exists(gt) else None
    kitchens = ctx.records.meta["kitchen"][ctx.test_rows]
    entry = compare(ctx.records, preds, ctx.test_rows, load_obstacles(gt, kitchens))
    ctx.cache["modes_preds"] = preds  # for the map
    for name, text in labels(runs).items():
        runs[name]["label"] = text
    return {
        "modes": {
            "runs": runs,
            "ground_truth": gt,
            "rules": {
                "min_weight": MIN_WEIGHT,
                "cover_radius_m": COVER_RADIUS,
                "dead_sigmas": DEAD_SIGMAS,
                "dead_floor_m": DEAD_FLOOR,
                "max_single_mode_change": MAX_CHANGE,
                "test": "paired two-sided t-test over tasks (scipy.stats.ttest_rel)",
            },
            **entry,
        }
    }


def plot(ctx: Context, report: dict) -> dict:
    entry = report["modes"]
    if "skipped" in entry or not entry["multi_mode"]["pairs"]:
        return {}
    draw(entry, os.path.join(ctx.workdir, PLOT))
    shown = maps.modes_map(ctx, ctx.cache["modes_preds"], entry)
    return {"modes": PLOT, **({"modes_map": shown} if shown else {})}


def draw(entry: dict, path: str) -> None:
    """Per-task MW2 of K = 1 against the mixture, and the rates of dead means and coverage."""
    plt = common.pyplot()
    multi, runs = entry["multi_mode"], entry["runs"]
    names = [k for k in METHODS if k in multi["all"]]
    pair = len(names) == 2
    ratios = [1, 1.5] if pair else [1]
    size = (12 if pair else 6.5, 4.4)
    fig, axes = plt.subplots(1, len(ratios), figsize=size, width_ratios=ratios, squeeze=False)
    axes = axes[0]
    if pair:
        ax = axes[0]
        a, b = (multi["per_task"][k]["mw2"] for k in names)
        ax.scatter(a, b, s=18, color="tab:purple", alpha=0.8)
        top = max([*a, *b, 0.1]) * 1.05
        ax.plot([0, top], [0, top], "--", color="0.5", lw=1)
        ax.set_xlim(0, top)
        ax.set_ylim(0, top)
        ax.set_aspect("equal")
        ax.set_xlabel(f"{runs[names[0]]['label']} MW2 (m)")
        ax.set_ylabel(f"{runs[names[1]]['label']} MW2 (m)")
        t = multi["tests"]["mw2"]
        below = int(np.sum(np.asarray(b) < np.asarray(a)))
        p = _p(t["p"]) if _finite(t["p"]) else "= —"
        ax.set_title(
            f"MW2 per multi-mode task ({below}/{len(a)} below the diagonal; paired t: p {p})",
            fontsize=9,
        )
    ax = axes[-1]
    bars = [
        ("dead mean\n(heaviest mode)", "dead_mean"),
        ("far from\nevery mode", "dead_far"),
        ("in an\nobstacle", "dead_in_obstacle"),
        ("dead\n(moments' mean)", "dead_moment_mean"),
        (f"true modes\ncovered ≤ {COVER_RADIUS} m", "covered_share"),
    ]
    # Without the synthetic ground truth there is no obstacle check: no bar for it.
    bars = [b for b in bars if any(_finite(multi["all"][k][b[1]]) for k in names)]
    width = 0.8 / len(names)
    for j, name in enumerate(names):
        values = [multi["all"][name][key] for _, key in bars]
        values = [v if _finite(v) else np.nan for v in values]
        x = np.arange(len(bars)) + (j - (len(names) - 1) / 2) * width
        ax.bar(x, values, width * 0.9, color=common.METHOD_COLOURS[name], label=runs[name]["label"])
        for xi, v in zip(x, values, strict=True):
            if np.isfinite(v):
                ax.text(xi, v + 0.01, f"{v:.0%}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(np.arange(len(bars)))
    ax.set_xticklabels([b for b, _ in bars], fontsize=8)
    ax.set_ylim(0, 1.1)
    ax.set_ylabel(f"share of the {multi['pairs']} multi-mode test pairs")
    ax.set_title("Dead means and coverage on tasks done in several places", fontsize=9)
    ax.legend(frameon=False, fontsize=8)
    common.save_figure(fig, path)


def headline(entry: dict) -> str:
    """One line of the section's numbers (report["modes"]), for the demo's summary."""
    if "skipped" in entry:
        return f"modes: skipped ({entry['skipped']})"
    runs, multi, single = entry["runs"], entry["multi_mode"], entry["single_mode"]
    names = [k for k in METHODS if k in runs]
    parts = []
    if multi["pairs"]:
        mw2 = " vs ".join(
            f"{runs[k]['label']} {_fmt(multi['all'][k]['mw2']['mean'])}" for k in names
        )
        dead = " vs ".join(_fmt(multi["all"][k]["dead_mean"], ".0%") for k in names)
        parts.append(f"multi-mode tasks ({multi['tasks']}): MW2 {mw2} m, dead mean {dead}")
        for key in ("mw2", "dead_mean"):
            t = multi["tests"].get(key)
            if t and t["t"] is not None:
                parts.append(f"{key} t({t['dof']}) = {t['t']:.2f}, p {_p(t['p'])}")
    if "within_5_percent" in single:
        change = _fmt(single["relative_change"][MAIN], "+.1%")
        every = single.get("within_5_percent_every_cell")
        parts.append(
            f"single-mode d_F change {change} (within 5%: {single['within_5_percent']}"
            + ("" if every is None else f"; in every cell: {every}")
            + ")"
        )
    return "modes: " + ("; ".join(parts) or "nothing to compare")


def _every_cell_text(single: dict) -> str:
    """'; in every cell: ...' (nothing for reports written before the per-cell check)."""
    if "within_5_percent_every_cell" not in single:
        return ""
    if single["within_5_percent_every_cell"]:
        return f", and within {MAX_CHANGE:.0%} in every cell"
    over = [c for c, v in single["relative_change"].items() if not (v <= MAX_CHANGE)]
    return f"; NOT within {MAX_CHANGE:.0%} in {', '.join(over)}"


def _modes_used_text(s: dict) -> str:
    """'1: 210, 2: 6, 3: 0 (3%)' from a summary's `modes_used` and `second_mode_share`
    ('—' for no pairs, and for summaries written before issue 26, which have neither)."""
    if "modes_used" not in s or not s["pairs"]:
        return "—"
    counts = ", ".join(f"{n}: {c}" for n, c in s["modes_used"].items())
    return f"{counts} ({_fmt(s['second_mode_share'], '.0%')})"


def _p(p) -> str:
    """'= 0.328' or '< 0.001': a p-value after its 'p'."""
    text = common.fmt_p(p)
    return text if text.startswith("<") else f"= {text}"


def _finite(x) -> bool:
    return x is not None and bool(np.isfinite(x))


def _fmt(x, spec: str = ".2f") -> str:
    return "—" if x is None else format(x, spec)


def markdown(r: dict) -> list[str]:
    entry = r["modes"]
    out = ["## Tasks done in more than one place (mixture regions)", ""]
    if "skipped" in entry:
        return [*out, f"Skipped: {entry['skipped']}.", ""]
    runs, multi, single = entry["runs"], entry["multi_mode"], entry["single_mode"]
    names = [k for k in METHODS if k in runs]
    out += [
        "Runs: " + "; ".join(f"{runs[k]['label']} `{runs[k]['run']}`" for k in names) + ".",
        "",
    ]
    if len(names) == 1:
        out += ["(No mixture run given (`--modes`): the evaluated run's numbers only.)", ""]
    if not multi["pairs"]:
        out += ["No test pair's task has more than one true mode.", ""]
    else:
        gt = "" if entry["ground_truth"] else " (no synthetic ground truth: no obstacle check)"
        out += [
            f"{multi['pairs']} test pairs (the three cells of Table I) of {multi['tasks']} tasks "
            "with more than one true mode. MW2: mixture Wasserstein distance to the true "
            f"mixture. Coverage: ground-plane distance from each true mode to the nearest "
            f"predicted mode of weight ≥ {MIN_WEIGHT}. Dead mean: the heaviest predicted mode's "
            f"mean (K = 1: the mean), where a robot would go, more than max({DEAD_SIGMAS:g} σ, "
            f"{DEAD_FLOOR:g} m) from every true mode, or inside an obstacle{gt}; 'beyond 2 σ' "
            "drops the floor (the fitted σ are a few cm, so it calls nearly every prediction "
            "dead); the last column applies the rule to the moment-matched mean instead.",
            "",
        ]
        rows = []
        for name in names:
            s = multi["all"][name]
            rows.append(
                [
                    runs[name]["label"],
                    fmt_stat(s["mw2"]),
                    fmt_stat(s["coverage"]),
                    _fmt(s["covered_share"], ".0%"),
                    _fmt(s["dead_mean"], ".0%"),
                    _fmt(s["dead_far"], ".0%"),
                    _fmt(s.get("dead_far_2sigma"), ".0%"),
                    _fmt(s["dead_in_obstacle"], ".0%"),
                    _fmt(s["dead_moment_mean"], ".0%"),
                ]
            )
        header = ["run", "MW2 (m) ↓", "coverage (m) ↓", f"covered ≤ {COVER_RADIUS} m ↑"]
        header += ["dead mean ↓", "far from every mode", "beyond 2 σ", "in an obstacle"]
        header += ["dead moments' mean"]
        out += [common.markdown_table(header, rows), ""]
        rows = [
            [CELL_TITLES[cell]]
            + [f"{fmt_stat(per[k]['mw2'])}, dead {_fmt(per[k]['dead_mean'], '.0%')}" for k in names]
            + [str(per[names[0]]["pairs"])]
            for cell, per in multi["cells"].items()
        ]
        out += ["Per cell (MW2 in m, dead-mean rate):", ""]
        out += [common.markdown_table(["cell", *(runs[k]["label"] for k in names), "pairs"], rows)]
        out += [""]
        out += [
            f"Predicted modes of weight ≥ {MIN_WEIGHT} per pair (pairs with 1, 2, ...; the "
            "share with a second such mode), per cell:",
            "",
        ]
        rows = [
            [CELL_TITLES[cell]] + [_modes_used_text(per[k]) for k in names]
            for cell, per in multi["cells"].items()
        ]
        out += [common.markdown_table(["cell", *(runs[k]["label"] for k in names)], rows), ""]
        if multi["tests"]:
            out += [
                f"Paired t-test over the {multi['tasks']} tasks ({runs[names[0]]['label']} vs "
                f"{runs[names[1]]['label']}; each task's value averaged over its multi-mode "
                "pairs; scipy.stats.ttest_rel, two-sided; t > 0: the mixture is lower):",
                "",
            ]
            rows = []
            for key, what, spec in (
                ("mw2", "MW2 (m)", ".3f"),
                ("dead_mean", "dead mean", ".1%"),
                ("dead_moment_mean", "dead moments' mean", ".1%"),
            ):
                t = multi["tests"][key]
                tt = f"t({t['dof']}) = {t['t']:.3f}" if t["t"] is not None else "—"
                means = f"{_fmt(t['mean_a'], spec)} vs {_fmt(t['mean_b'], spec)}"
                rows.append([what, means, tt, common.fmt_p(t["p"])])
            out += [common.markdown_table(["metric", "mean over tasks", "t", "p"], rows), ""]
        if "modes" in r.get("plots", {}):
            out += [f"![modes]({r['plots']['modes']})", ""]
        if "modes_map" in r.get("plots", {}):
            out += [f"![modes map]({r['plots']['modes_map']['file']})", ""]
    out += [
        f"Single-mode tasks ({single['pairs']} pairs): d_F (m) of the predicted region "
        "(a mixture's moment-matched region), mean ± std over pairs, as in Table I:",
        "",
    ]
    rows = []
    for cell, per in single["cells"].items():
        row = [CELL_TITLES[cell]] + [fmt_stat(per[k]) for k in names]
        if len(names) == 2:
            row.append(_fmt(single["relative_change"][cell], "+.1%"))
        rows.append(row + [str(per[names[0]]["n"])])
    header = ["cell", *(f"{runs[k]['label']} d_F ↓" for k in names)]
    header += ["change"] if len(names) == 2 else []
    out += [common.markdown_table([*header, "pairs"], rows), ""]
    if "test" in single:
        t = single["test"]
        verdict = "within" if single["within_5_percent"] else "NOT within"
        tt = f"no test ({t['n']} task{'' if t['n'] == 1 else 's'})"
        if t["t"] is not None:
            tt = f"t({t['dof']}) = {t['t']:.3f}, p {_p(t['p'])} over {t['n']} tasks"
        out += [
            f"Across the single-mode unseen tasks (Table I's test): {tt}. The mixture's d_F on "
            f"unseen images × unseen tasks is {verdict} {MAX_CHANGE:.0%} of K = 1's"
            + _every_cell_text(single)
            + ".",
            "",
        ]
    return out
