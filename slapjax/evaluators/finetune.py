"""Per-scene fine-tuning (the paper's Table III): does one demonstration adapt SLAP to a kitchen?

Each fine-tuning run starts from the base run (`init_from`) and trains on
every image of one demonstration take (`data.takes`; `model.train_vision`
tells head-only "head" from "all"). For each demonstration, its kitchen's
pairs of (a) the demonstration's unseen tasks on all of its images (same
activity, tasks not in the demonstration's training pairs) and (b) every task
of the kitchen's other takes on their images (other activities of the same
kitchen). With several demonstrations, "pooled" holds all their pairs.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

from slapjax.evaluators import common
from slapjax.evaluators.common import METHOD_COLOURS, fmt_stat
from slapjax.evaluators.methods import Slap, d_f
from slapjax.evaluators.records import Context
from slapjax.selection import Selection

PLOT = "finetune.png"
POOLED = "pooled"
FT_METHODS = (
    ("clip_nn", "CLIP-NN"),
    ("base", "SLAP (base)"),
    ("head", "SLAP (FT A)"),
    ("all", "SLAP (FT all)"),
)


def finetune_runs(folder: str) -> list[dict]:
    """Fine-tuning runs below `folder`: [{workdir, take, kind}] (kind 'head' or 'all')."""
    found = []
    for dirpath, dirnames, filenames in os.walk(folder):
        if "config.json" not in filenames:
            continue
        dirnames[:] = []  # a run folder's own subfolders are checkpoints, not runs
        with open(os.path.join(dirpath, "config.json")) as f:
            config = json.load(f)
        takes = Selection.from_config(config).takes
        if not config.get("init_from") or len(takes) != 1:
            continue
        if not os.path.isdir(os.path.join(dirpath, "checkpoints")):
            continue
        kind = "all" if config.get("model", {}).get("train_vision", False) else "head"
        found.append({"workdir": dirpath, "take": takes[0], "kind": kind})
    return sorted(found, key=lambda r: (r["take"], r["kind"]))


def finetune(records, base: Slap, clip_nn, emb, runs: list[dict], excluded) -> dict:
    """{take: results of its demo, ..., "pooled": all demos' pairs} (see the module docstring)."""
    out, pooled = {}, {}
    take_kitchen = {t["take_name"]: t["kitchen"] for t in records.table["takes"]}
    by_take: dict[str, dict] = {}
    for r in runs:
        by_take.setdefault(r["take"], {})[r["kind"]] = r["workdir"]
    for take, kinds in by_take.items():
        if take not in take_kitchen:
            print(f"[eval] skipping fine-tuning runs of unknown take {take!r}", file=sys.stderr)
            continue
        kitchen = take_kitchen[take]
        in_kitchen = records.rows(kitchens=[kitchen])
        demo = records.rows(takes=[take])
        others = in_kitchen & ~demo
        mask = np.asarray(records.meta["task_mask"], bool)
        sets = {"demo_unseen": mask & demo[:, None] & ~records.meta["task_seen"]}
        if others.any():
            sets["other_takes"] = mask & others[:, None]
        methods = {"base": base}
        for kind, wd in kinds.items():
            methods[kind] = Slap.load(wd)
        if clip_nn is not None:
            methods["clip_nn"] = clip_nn
        res = {
            "kitchen": kitchen,
            "held_out_of_base": kitchen in excluded,
            "runs": kinds,
            "demo_images": int(demo.sum()),
            "other_take_images": int(others.sum()),
        }
        for name, method in methods.items():
            e = d_f(method.grid(emb, records, in_kitchen), records)
            for set_name, m in sets.items():
                res.setdefault(set_name, {})[name] = common.summary(e[m])
                pooled.setdefault(set_name, {}).setdefault(name, []).append(e[m])
        out[take] = res
    if len(out) > 1:
        # Every demonstration's pairs together (each demo is its own fine-tuning).
        out[POOLED] = {"kitchen": "all demos", "held_out_of_base": True, "runs": {}}
        for set_name, per in pooled.items():
            out[POOLED][set_name] = {k: common.summary(np.concatenate(v)) for k, v in per.items()}
    return out


def finetune_table(results: dict, test_set: str = "demo_unseen") -> str:
    """Table III as markdown from {take: {"kitchen", test_set: {method: summary}}}.

    One column per demonstration (kitchen, take), one row per method of
    FT_METHODS present in any column; the best mean of a column in bold.
    """
    takes = [t for t in results if test_set in results[t]]
    header = [""] + [
        "all demos d_F ↓" if t == POOLED else f"{results[t]['kitchen']} ({t}) d_F ↓" for t in takes
    ]
    best = {}
    for t in takes:
        means = {m: s["mean"] for m, s in results[t][test_set].items() if s and s.get("n")}
        best[t] = min(means, key=means.get) if means else None
    rows = []
    for key, label in FT_METHODS:
        if not any(key in results[t][test_set] for t in takes):
            continue
        row = [label]
        for t in takes:
            cell = fmt_stat(results[t][test_set].get(key))
            row.append(f"**{cell}**" if best[t] == key else cell)
        rows.append(row)
    return common.markdown_table(header, rows)


# =============================================================================
# The report's section
# =============================================================================


def compute(ctx: Context, report: dict) -> dict:
    folder = ctx.finetune_dir
    runs = finetune_runs(folder) if folder and os.path.isdir(folder) else []
    if not runs:
        return {"finetune": {}}
    ctx.say(f"per-scene fine-tuning ({len(runs)} runs under {folder})")
    base, clip_nn = ctx.methods["slap"], ctx.methods["clip_nn"]
    excluded = ctx.selection.exclude_kitchens
    return {"finetune": finetune(ctx.records, base, clip_nn, ctx.emb, runs, excluded)}


def plot(ctx: Context, report: dict) -> dict:
    if not report["finetune"]:
        return {}
    draw(report["finetune"], os.path.join(ctx.workdir, PLOT))
    return {"finetune": PLOT}


def draw(ft: dict, path: str) -> None:
    """Mean +- std d_F on each demonstration's unseen tasks, one bar per method."""
    plt = common.pyplot()
    takes = list(ft)
    keys = [k for k, _ in FT_METHODS if any(k in ft[t]["demo_unseen"] for t in takes)]
    fig, ax = plt.subplots(figsize=(2.2 + 1.8 * len(takes), 3.8))
    width = 0.8 / max(len(keys), 1)
    for j, key in enumerate(keys):
        means = [ft[t]["demo_unseen"].get(key, {}).get("mean", np.nan) for t in takes]
        stds = [ft[t]["demo_unseen"].get(key, {}).get("std", np.nan) for t in takes]
        x = np.arange(len(takes)) + (j - (len(keys) - 1) / 2) * width
        ax.bar(
            x,
            means,
            width,
            yerr=stds,
            capsize=3,
            label=dict(FT_METHODS)[key],
            color=METHOD_COLOURS.get(key),
        )
    ax.set_xticks(np.arange(len(takes)))
    ax.set_xticklabels(
        ["all demos\n(pooled)" if t == POOLED else f"{ft[t]['kitchen']}\n(demo {t})" for t in takes]
    )
    ax.set_ylabel("d_F on the demo's unseen tasks (m)")
    ax.set_title("Per-scene fine-tuning on one demonstration")
    ax.legend(frameon=False, fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    common.save_figure(fig, path)


def markdown(r: dict) -> list[str]:
    out = ["## Per-scene fine-tuning (Table III)", ""]
    ft = r["finetune"]
    if not ft:
        return [
            *out,
            "No fine-tuning runs were given (`--finetune DIR`, made by "
            "`experiments/finetune_head.py` / `finetune_all.py`).",
            "",
        ]
    out += [
        "Each fine-tuning run starts from the base run and trains on every image of one "
        "demonstration take (its seen tasks). d_F (m), mean ± std over pairs. (a) The "
        "demonstration's unseen tasks on all of its images (the paper's setting: same "
        "activity, tasks not in the demonstration's training pairs):",
        "",
        finetune_table(ft, "demo_unseen"),
        "",
    ]
    if any("other_takes" in v for v in ft.values()):
        out += [
            "(b) Every task of the kitchen's other takes (other activities) on their images:",
            "",
            finetune_table(ft, "other_takes"),
            "",
        ]
    notes = sorted({v["kitchen"] for v in ft.values() if not v["held_out_of_base"]})
    if notes:
        out += [f"Note: {', '.join(notes)} was not held out of the base run's training.", ""]
    return [*out, f"![finetune]({r['plots']['finetune']})", ""]
