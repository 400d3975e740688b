"""Online adaptation beside Table III: the adapter's curve on each streamed demonstration.

`python -m slapjax adapt --workdir RUN --take TAKE` writes RUN/adapt/TAKE/adapt.json
(`experiments/orchestrate/adapt.py`): d_F on the take's unseen tasks and on the trained
kitchens' held-out images after every update, and the update and prediction latencies.
This section reads every such file of the evaluated run and sets the end of each curve
beside the offline fine-tuning of the same take (the `finetune` section, when present).
"""

from __future__ import annotations

import json
import os

import numpy as np

from slapjax.evaluators import common
from slapjax.evaluators.records import Context

FOLDER = "adapt"
ADAPT_JSON = "adapt.json"
PLOT = "online.png"


def load(folder: str) -> dict:
    """{take: adapt.json} of every take folder under `folder` (none: {})."""
    out = {}
    if not os.path.isdir(folder):
        return out
    for name in sorted(os.listdir(folder)):
        path = os.path.join(folder, name, ADAPT_JSON)
        if not os.path.exists(path):
            continue
        with open(path) as f:
            summary = json.load(f)
        out[summary.get("take", name)] = summary
    return out


def _offline(report: dict, take: str, method: str) -> float | None:
    cell = report.get("finetune", {}).get(take, {}).get("demo_unseen", {}).get(method)
    return cell.get("mean") if cell and cell.get("n") else None


def compute(ctx: Context, report: dict) -> dict:
    found = load(os.path.join(ctx.workdir, FOLDER))
    if found:
        ctx.say(f"online adaptation ({len(found)} streamed takes)")
    out = {}
    for take, s in found.items():
        out[take] = {
            "kitchen": s.get("kitchen"),
            "speed": s.get("speed"),
            "final": s["final"],
            "update_seconds": s["update_seconds"],
            "predict_ms": s["predict_ms"],
            "curve": [
                {k: c.get(k) for k in ("tasks_seen", "stream_time", "unseen_dF")}
                | {"trained_kitchens_dF": c.get("trained_kitchens_dF")}
                for c in s["curve"]
            ],
            "finetune_head_dF": _offline(report, take, "head"),
            "finetune_all_dF": _offline(report, take, "all"),
        }
    return {"online": out, "online_summary": summary(out)}


def summary(online: dict) -> dict:
    """Means over the streamed takes (each take weighs the same) of the final numbers."""
    keys = ("base_unseen_dF", "unseen_dF", "trained_kitchens_dF_before",
            "trained_kitchens_dF_after")  # fmt: skip
    rows = list(online.values())
    out = {"takes": len(rows)}
    for key in keys:
        vals = [e["final"].get(key) for e in rows]
        out[key] = float(np.mean(vals)) if rows and None not in vals else None
    ft = [e.get("finetune_head_dF") for e in rows]
    out["finetune_head_dF"] = float(np.mean(ft)) if rows and None not in ft else None
    if out["unseen_dF"] is not None and out["finetune_head_dF"]:
        out["online_vs_finetune_head"] = out["unseen_dF"] / out["finetune_head_dF"] - 1.0
    before, after = out["trained_kitchens_dF_before"], out["trained_kitchens_dF_after"]
    if before and after is not None:
        out["trained_kitchens_rise"] = after / before - 1.0
    out["update_p99_max"] = (
        max((e["update_seconds"].get("p99") or 0.0) for e in rows) if rows else None
    )
    out["predict_p99_max"] = (
        max((e["predict_ms"].get("p99") or 0.0) for e in rows) if rows else None
    )
    return out


def plot(ctx: Context, report: dict) -> dict:
    if not report.get("online"):
        return {}
    draw(report["online"], os.path.join(ctx.workdir, PLOT))
    return {"online": PLOT}


def _values(curve, key) -> np.ndarray:
    return np.array([np.nan if c[key] is None else c[key] for c in curve], np.float64)


def draw(online: dict, path: str) -> None:
    """d_F against the tasks seen: unseen tasks (left, with FT A's level), trained kitchens."""
    plt = common.pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for k, (take, r) in enumerate(online.items()):
        colour = f"C{k % 10}"
        x = [c["tasks_seen"] for c in r["curve"]]
        axes[0].plot(x, _values(r["curve"], "unseen_dF"), "o-", color=colour, label=take)
        if r.get("finetune_head_dF") is not None:
            axes[0].axhline(r["finetune_head_dF"], color=colour, ls="--", lw=1)
        axes[1].plot(x, _values(r["curve"], "trained_kitchens_dF"), "s-", color=colour)
        before = r["final"].get("trained_kitchens_dF_before")
        if before is not None and k == 0:
            axes[1].axhline(1.05 * before, color="grey", ls=":", label="+5% of before")
            axes[1].legend(frameon=False, fontsize=8)
    axes[0].set_title("the demonstration's unseen tasks\n(dashed: offline FT A, Table III)")
    axes[1].set_title("held-out images of the trained kitchens")
    for ax in axes:
        ax.set_xlabel("tasks seen in the stream")
        ax.set_ylabel("d_F (m)")
    axes[0].legend(
        frameon=False, fontsize=8, loc="upper left", bbox_to_anchor=(-0.02, -0.18), ncol=3
    )
    common.save_figure(fig, path)


def _f(v, digits=2) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _row(name: str, d: dict, finetune, updates: str, update_s: str, predict_p99) -> list[str]:
    """A row of the table; the d_F cells from `d`: a take's final numbers, or their means."""
    return [
        name,
        _f(d.get("base_unseen_dF")),
        _f(finetune),
        f"**{_f(d.get('unseen_dF'))}**",
        f"{_f(d.get('trained_kitchens_dF_before'))} → {_f(d.get('trained_kitchens_dF_after'))}",
        updates,
        update_s,
        _f(predict_p99, 1),
    ]


def markdown(r: dict) -> list[str]:
    online = r.get("online")
    out = ["## Online adaptation (beyond the paper)", ""]
    if not online:
        return [
            *out,
            "No streamed demonstrations (`python -m slapjax adapt --workdir RUN --take TAKE` "
            "writes RUN/adapt/TAKE/adapt.json).",
            "",
        ]
    out += [
        "The demonstration streams in (frames, poses, task segments) while the model keeps "
        "answering; each task's region is fitted when its segment ends and the head is updated "
        "in the background with replay of the training data. d_F (m) on the demonstration's "
        "unseen tasks after the stream, beside the offline fine-tuning of Table III, and on the "
        "trained kitchens' held-out images before and after:",
        "",
    ]
    header = [
        "demonstration",
        "base",
        "FT A (offline)",
        "online",
        "trained kitchens",
        "updates",
        "update p50 / p99 (s)",
        "predict p99 (ms)",
    ]
    rows = []
    for take, e in online.items():
        f, u = e["final"], e["update_seconds"]
        rows.append(
            _row(
                f"{e['kitchen']} ({take})",
                f,
                e.get("finetune_head_dF"),
                str(f.get("updates", "")),
                f"{_f(u.get('p50'), 3)} / {_f(u.get('p99'), 3)}",
                e["predict_ms"].get("p99"),
            )
        )
    m = r.get("online_summary") or {}
    if m.get("takes", 0) > 1:
        rows.append(
            _row(
                f"**mean over {m['takes']} takes**",
                m,
                m.get("finetune_head_dF"),
                "",
                f"max p99 {_f(m.get('update_p99_max'), 3)}",
                m.get("predict_p99_max"),
            )
        )
    out += [common.markdown_table(header, rows), ""]
    if m.get("online_vs_finetune_head") is not None and m.get("trained_kitchens_rise") is not None:
        out += [
            f"Online against offline FT A: {m['online_vs_finetune_head'] * 100:+.1f}% d_F on the "
            f"unseen tasks; the trained kitchens' d_F moved "
            f"{m['trained_kitchens_rise'] * 100:+.1f}% (means over the streamed takes).",
            "",
        ]
    if "online" in r.get("plots", {}):
        out += [f"![online]({r['plots']['online']})", ""]
    return out
