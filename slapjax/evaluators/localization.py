"""Task localization (the paper's Table I): how far is each predicted region from the truth?

d_F of every (image, task) pair in each of the three cells (unseen image x
unseen task, seen image x unseen task, unseen image x seen task; `common.CELLS`),
over the still frames (the paper's images, also in a dataset prepared with
--images all). The per-kitchen table is mean +- std over the pairs of the first
cell. The paired t-test (scipy.stats.ttest_rel) is across the unseen tasks of
the test kitchens, each task's d_F averaged over the held-out images of its take.

Two more cells, `novel_view_seen_task` and `novel_view_unseen_task`, score the
views a robot has (`evaluators.novel_views`: rendered robot views of the
synthetic kitchens, or a real dataset's held-out moving frames); their source,
views and paired tests are `localization.novel_view`.
"""

from __future__ import annotations

import os

import numpy as np

from slapjax.evaluators import common, novel_views
from slapjax.evaluators.common import CELL_TITLES, METHOD_COLOURS, METHOD_LABELS, fmt_stat
from slapjax.evaluators.methods import d_f
from slapjax.evaluators.records import Context

PLOT = "localization.png"
# (a, b) pairs of methods compared by the paired t-test, when both ran.
TESTS = (("clip_nn", "slap"), ("clip_nn", "slap_ev_frozen"), ("slap_ev_frozen", "slap"))


def errors_and_masks(records, preds: dict, test_rows) -> tuple[dict, dict]:
    """({method: d_F [N, T]}, {cell: pair mask [N, T]}) over the test records."""
    masks = common.cell_masks(
        records.meta["heldout"],
        records.meta["task_seen"],
        records.meta["task_mask"],
        test_rows,
        records.meta["still"],
    )
    return {k: d_f(p, records) for k, p in preds.items()}, masks


def localization(records, preds: dict, test_rows) -> dict:
    errors, masks = errors_and_masks(records, preds, test_rows)
    out = {"cells": {}, "per_kitchen": {}, "tests": {}, "per_task": {}}
    for cell, m in masks.items():
        out["cells"][cell] = {k: common.summary(e[m]) for k, e in errors.items()}
    main = masks["unseen_image_unseen_task"]
    for k, e in errors.items():
        for kitchen, s in common.group_summaries(e, main, records.meta["kitchen"]).items():
            out["per_kitchen"].setdefault(kitchen, {})[k] = s
    per_task = {
        k: common.per_task_means(e, main, records.meta["task_index"]) for k, e in errors.items()
    }
    out["per_task"] = {
        k: {"tasks": t.tolist(), "d_F": m.tolist()} for k, (t, m) in per_task.items()
    }
    for a, b in TESTS:
        if a in per_task and b in per_task:
            out["tests"][f"{a}_vs_{b}"] = common.paired_test(per_task[a][1], per_task[b][1])
    return out


# =============================================================================
# The report's section
# =============================================================================


def compute(ctx: Context, report: dict) -> dict:
    ctx.say("task localization")
    out = localization(ctx.records, ctx.preds, ctx.test_rows)
    novel = novel_views.compute(ctx)
    out["cells"].update(novel.pop("cells"))
    out["novel_view"] = novel
    return {"localization": out}


def plot(ctx: Context, report: dict) -> dict:
    errors, masks = errors_and_masks(ctx.records, ctx.preds, ctx.test_rows)
    data = {c: {k: e[m] for k, e in errors.items()} for c, m in masks.items()}
    if "novel_views" in ctx.cache:
        views, errs = ctx.cache["novel_views"]
        for cell, seen in novel_views.CELLS.items():
            data[cell] = {k: e[views.seen == seen] for k, e in errs.items()}
    draw(data, os.path.join(ctx.workdir, PLOT))
    return {"localization": PLOT, **novel_views.plot(ctx)}


def draw(data: dict, path: str) -> None:
    """Box plots of d_F per cell, one box per method: `data` is {cell: {method: d_F [P]}}."""
    plt = common.pyplot()
    first = next(iter(data.values()))
    names = [k for k in ("clip_nn", "slap_ev_frozen", "slap") if k in first]
    fig, ax = plt.subplots(figsize=(8 + 2 * max(0, len(data) - 3), 4))
    width = 0.8 / len(names)
    for j, name in enumerate(names):
        data_j = [np.asarray(per[name]) for per in data.values()]
        data_j = [d[np.isfinite(d)] for d in data_j]
        pos = np.arange(len(data)) + (j - (len(names) - 1) / 2) * width
        bp = ax.boxplot(
            [d if len(d) else [np.nan] for d in data_j],
            positions=pos,
            widths=width * 0.85,
            patch_artist=True,
            showfliers=True,
            flierprops={"markersize": 2, "alpha": 0.4},
            medianprops={"color": "k"},
        )
        for box in bp["boxes"]:
            box.set_facecolor(METHOD_COLOURS[name])
        ax.plot([], [], "s", color=METHOD_COLOURS[name], label=METHOD_LABELS[name])
    titles = {**CELL_TITLES, **novel_views.CELL_TITLES}
    ax.set_xticks(np.arange(len(data)))
    ax.set_xticklabels([titles[c].replace(", ", "\n") for c in data])
    ax.axvline(0.5, ls="--", color="0.5", lw=1)
    if len(data) > 3:  # the robot's views apart from the dataset's frames
        ax.axvline(2.5, ls="-", color="0.3", lw=1)
    ax.set_ylabel("Fréchet distance d_F (m)")
    ax.set_title("Task localization error per image-task pair")
    ax.legend(frameon=False)
    common.save_figure(fig, path)


def _mean_or_inf(s) -> float:
    return s["mean"] if s and s.get("n") and s.get("mean") is not None else float("inf")


def markdown(r: dict) -> list[str]:
    loc = r["localization"]
    out = [
        "## Task localization (Table I)",
        "",
        "d_F (m) on unseen images × unseen tasks, mean ± std over image-task pairs.",
        "",
    ]
    allc = loc["cells"]["unseen_image_unseen_task"]
    cols = [k for k in ("clip_nn", "slap_ev_frozen", "slap") if k in allc]
    rows = []
    for kitchen, per in loc["per_kitchen"].items():
        best = min(cols, key=lambda c: _mean_or_inf(per.get(c)))
        rows.append(
            [kitchen]
            + [(f"**{fmt_stat(per.get(c))}**" if c == best else fmt_stat(per.get(c))) for c in cols]
            + [str(per[cols[0]]["n"])]
        )
    rows.append(["*all*"] + [fmt_stat(allc[c]) for c in cols] + [str(allc[cols[0]]["n"])])
    header = ["kitchen"] + [f"{METHOD_LABELS[c]} d_F ↓" for c in cols] + ["pairs"]
    out += [common.markdown_table(header, rows), ""]
    out += [
        "Paired t-test across unseen tasks (each task's d_F averaged over the held-out "
        "images of its take; scipy.stats.ttest_rel, two-sided):",
        "",
    ]
    rows = []
    for key, t in loc["tests"].items():
        a, b = key.split("_vs_")
        rows.append(
            [
                f"{METHOD_LABELS[a]} vs {METHOD_LABELS[b]}",
                f"{t['mean_a']:.3f} vs {t['mean_b']:.3f}",
                f"t({t['dof']}) = {t['t']:.3f}" if t["t"] is not None else "—",
                common.fmt_p(t["p"]),
            ]
        )
    out += [common.markdown_table(["comparison", "mean d_F (m)", "t", "p"], rows), ""]
    titles = {**CELL_TITLES, **novel_views.CELL_TITLES}
    out += [f"All {len(loc['cells'])} cells, mean ± std (median) over pairs:", ""]
    rows = []
    for cell, per in loc["cells"].items():
        rows.append(
            [titles[cell]]
            + [
                f"{fmt_stat(per[c])} ({per[c]['median']:.2f})" if per.get(c, {}).get("n") else "—"
                for c in cols
            ]
            + [str(per[cols[0]]["n"]) if cols[0] in per else "0"]
        )
    out += [
        common.markdown_table(["cell"] + [METHOD_LABELS[c] for c in cols] + ["pairs"], rows),
        "",
        f"![localization]({r['plots']['localization']})",
        "",
    ]
    if "novel_view" in loc:
        out += novel_views.markdown(loc["novel_view"])
        if "novel_views" in r["plots"]:
            out += [f"![robot views]({r['plots']['novel_views']})", ""]
    return out
