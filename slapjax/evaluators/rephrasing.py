"""Rephrasing stability: does a task said in other words land in the same place?

For every (held-out image, unseen task) pair, the task's description and its
rephrasings are predicted; the spread is the RMS horizontal distance of the
predicted positions to their mean, sqrt(var_x + var_y); the table is its mean
over pairs. No figure.
"""

from __future__ import annotations

import numpy as np

from slapjax.evaluators import common
from slapjax.evaluators.common import METHOD_LABELS, fmt_stat
from slapjax.evaluators.records import Context


def phrase_spread(positions, valid) -> np.ndarray:
    """[P] horizontal spread of P sets of predicted positions [P, R, 3] over phrasings.

    sqrt(var_x + var_y) over the valid phrasings of each set (population
    variance), i.e. the RMS horizontal distance to their mean; NaN for sets
    with fewer than two phrasings.
    """
    p = np.asarray(positions, np.float64)[..., :2]
    w = np.asarray(valid, bool)
    n = w.sum(axis=1)
    safe = np.maximum(n, 1)[:, None]
    mean = np.where(w[..., None], p, 0.0).sum(axis=1) / safe
    d2 = np.where(w, np.sum((p - mean[:, None]) ** 2, axis=-1), 0.0).sum(axis=1)
    return np.where(n >= 2, np.sqrt(d2 / np.maximum(n, 1)), np.nan)


def rephrasing(records, methods: dict, emb, test_rows) -> dict:
    """Spread summary per method over the (held-out image, unseen task) pairs."""
    mask = common.cell_masks(
        records.meta["heldout"],
        records.meta["task_seen"],
        records.meta["task_mask"],
        test_rows,
        records.meta["still"],
    )["unseen_image_unseen_task"]
    ri, ti = np.nonzero(mask)
    g = records.meta["task_index"][ri, ti]
    # [tasks, R] strings: the description, then the rephrasings, padded with "".
    phrasings = [[t["description"], *t.get("rephrasings", [])] for t in records.tasks]
    width = max((len(p) for p in phrasings), default=1)
    table = np.array([p + [""] * (width - len(p)) for p in phrasings], dtype=object)
    strings = table[g] if len(g) else np.zeros((0, width), object)
    valid = strings != ""
    out = {"pairs": int(len(ri)), "phrasings_per_task": float(valid.sum(1).mean()) if len(g) else 0}
    out["methods"] = {}
    for name, method in methods.items():
        if not len(ri) or width < 2:
            out["methods"][name] = common.summary([])
            continue
        pos = method.phrasings(emb, records, ri, ti, strings.astype(str))
        out["methods"][name] = common.summary(phrase_spread(pos, valid))
    return out


# =============================================================================
# The report's section
# =============================================================================


def compute(ctx: Context, report: dict) -> dict:
    ctx.say("rephrasing stability")
    return {"rephrasing": rephrasing(ctx.records, ctx.methods, ctx.emb, ctx.test_rows)}


def plot(ctx: Context, report: dict) -> dict:
    return {}


def markdown(r: dict) -> list[str]:
    rep = r["rephrasing"]
    return [
        "## Rephrasing stability",
        "",
        f"{rep['pairs']} pairs (held-out image, unseen task), {rep['phrasings_per_task']:.1f} "
        "phrasings per task on average (the description and the dataset's rephrasings). Spread: "
        "RMS horizontal distance of the predicted positions to their mean, averaged over pairs.",
        "",
        common.markdown_table(
            ["method", "spread (m) ↓"],
            [[METHOD_LABELS[k], fmt_stat(v, 3)] for k, v in rep["methods"].items()],
        ),
        "",
    ]
