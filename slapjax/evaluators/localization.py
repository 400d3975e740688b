"""Task localization (the paper's Table I): how far is each predicted region from the truth?

d_F of every (image, task) pair in each of the three cells (unseen image x
unseen task, seen image x unseen task, unseen image x seen task; `common.CELLS`).
The per-kitchen table is mean +- std over the pairs of the first cell. The
paired t-test (scipy.stats.ttest_rel) is across the unseen tasks of the test
kitchens, each task's d_F averaged over the held-out images of its take.
"""

from __future__ import annotations

import os

import numpy as np

from slapjax.evaluators import common
from slapjax.evaluators.common import CELL_TITLES, METHOD_COLOURS, METHOD_LABELS, fmt_stat
from slapjax.evaluators.methods import d_f
from slapjax.evaluators.records import Context

PLOT = "localization.png"
# (a, b) pairs of methods compared by the paired t-test, when both ran.
TESTS = (("clip_nn", "slap"), ("clip_nn", "slap_ev_frozen"), ("slap_ev_frozen", "slap"))


def errors_and_masks(records, preds: dict, test_rows) -> tuple[dict, dict]:
    """({method: d_F [N, T]}, {cell: pair mask [N, T]}) over the test records."""
    masks = common.cell_masks(
        records.meta["heldout"], records.meta["task_seen"], records.meta["task_mask"], test_rows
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
    return {"localization": localization(ctx.records, ctx.preds, ctx.test_rows)}


def plot(ctx: Context, report: dict) -> dict:
    errors, masks = errors_and_masks(ctx.records, ctx.preds, ctx.test_rows)
    draw(errors, masks, os.path.join(ctx.workdir, PLOT))
    return {"localization": PLOT}


def draw(errors: dict, masks: dict, path: str) -> None:
    """Box plots of d_F per cell, one box per method."""
    plt = common.pyplot()
    names = [k for k in ("clip_nn", "slap_ev_frozen", "slap") if k in errors]
    fig, ax = plt.subplots(figsize=(8, 4))
    width = 0.8 / len(names)
    for j, name in enumerate(names):
        data = [errors[name][m][np.isfinite(errors[name][m])] for m in masks.values()]
        pos = np.arange(len(masks)) + (j - (len(names) - 1) / 2) * width
        bp = ax.boxplot(
            [d if len(d) else [np.nan] for d in data],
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
    ax.set_xticks(np.arange(len(masks)))
    ax.set_xticklabels([CELL_TITLES[c].replace(", ", "\n") for c in masks])
    ax.axvline(0.5, ls="--", color="0.5", lw=1)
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
    out += ["All three cells, mean ± std (median) over pairs:", ""]
    rows = []
    for cell, per in loc["cells"].items():
        rows.append(
            [CELL_TITLES[cell]]
            + [f"{fmt_stat(per[c])} ({per[c]['median']:.2f})" if per[c]["n"] else "—" for c in cols]
            + [str(per[cols[0]]["n"])]
        )
    return [
        *out,
        common.markdown_table(["cell"] + [METHOD_LABELS[c] for c in cols] + ["pairs"], rows),
        "",
        f"![localization]({r['plots']['localization']})",
        "",
    ]
