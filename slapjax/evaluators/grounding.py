"""Affordance grounding: which of three tasks is being done where this image was taken?

Every held-out image of a test kitchen whose frame has an active task, in a
take with at least three tasks. Three tasks of the take are drawn (the active
one and two others, seeded by the record index, order shuffled). SLAP answers
the task whose predicted region is nearest the viewer: the smallest d_F
between the predicted region and a point region at the viewer (mu = 0 in the
ego frame, sigma = 0), i.e. sqrt(|mu|^2 + 2 sigma^2). CLIP-NN answers the
highest cosine similarity between the image's pretrained CLIP embedding and
the task's text embedding. The same rule applied to the true regions is
reported as the ceiling the rule allows.
"""

from __future__ import annotations

import os

import numpy as np

from slapjax.evaluators import common
from slapjax.evaluators.common import METHOD_COLOURS, METHOD_LABELS
from slapjax.evaluators.records import Context

PLOT = "grounding.png"


def draw_candidates(active_target, task_mask, rows, seed: int, k: int = 3):
    """Multiple-choice sets for grounding.

    For each row of `rows` (record indices) with an active target and at
    least k real targets: the active slot plus k-1 other slots drawn without
    replacement, in shuffled order. The draw for a record depends only on
    (seed, record), not on which other rows are evaluated.
    Returns (rows kept [n], candidate slots [n, k], position of the answer [n]).
    """
    active_target = np.asarray(active_target)
    task_mask = np.asarray(task_mask, bool)
    kept, cands, answers = [], [], []
    for r in np.asarray(rows, np.int64):
        a = int(active_target[r])
        others = [t for t in np.flatnonzero(task_mask[r]) if t != a]
        if a < 0 or not task_mask[r, a] or len(others) < k - 1:
            continue
        rng = np.random.default_rng([seed, int(r)])
        c = np.array([a, *rng.choice(others, size=k - 1, replace=False)], np.int64)
        c = c[rng.permutation(k)]
        kept.append(r)
        cands.append(c)
        answers.append(int(np.flatnonzero(c == a)[0]))
    if not kept:
        return np.zeros(0, np.int64), np.zeros((0, k), np.int64), np.zeros(0, np.int64)
    return np.asarray(kept), np.stack(cands), np.asarray(answers)


def choose(scores, lowest: bool) -> np.ndarray:
    """Index of the chosen candidate per row (first on ties)."""
    scores = np.asarray(scores, np.float64)
    return np.argmin(scores, axis=1) if lowest else np.argmax(scores, axis=1)


def grounding(records, preds: dict, test_rows, seed: int) -> dict:
    """Accuracy of every method's scores (and of the true regions) on the drawn sets."""
    rows = np.flatnonzero(test_rows & records.meta["heldout"] & records.meta["still"])
    kept, cand, answer = draw_candidates(
        records.meta["active_target"], records.meta["task_mask"], rows, seed
    )
    chance = 1.0 / cand.shape[1]
    out = {"chance": chance, "images": int(len(kept)), "methods": {}}
    truth = -common.viewer_distance(records.meta["target_mean"], records.meta["target_sigma"])
    scored = {**{k: p.score for k, p in preds.items()}, "truth": truth}
    seen_active = records.meta["task_seen"][kept, records.meta["active_target"][kept]]
    for name, score in scored.items():
        s = score[kept[:, None], cand]
        correct = choose(s, lowest=False) == answer
        res = common.accuracy_summary(correct, chance)
        res["active_seen"] = common.accuracy_summary(correct[seen_active], chance)
        res["active_unseen"] = common.accuracy_summary(correct[~seen_active], chance)
        out["methods"][name] = res
    return out


# =============================================================================
# The report's section
# =============================================================================


def compute(ctx: Context, report: dict) -> dict:
    ctx.say("affordance grounding")
    return {"grounding": grounding(ctx.records, ctx.preds, ctx.test_rows, ctx.seed)}


def plot(ctx: Context, report: dict) -> dict:
    draw(report["grounding"], os.path.join(ctx.workdir, PLOT))
    return {"grounding": PLOT}


def draw(grounding: dict, path: str) -> None:
    """Accuracy per method with its 95% interval, the true regions hatched, chance dashed."""
    plt = common.pyplot()
    names = [k for k in ("clip_nn", "slap_ev_frozen", "slap", "truth") if k in grounding["methods"]]
    labels = [METHOD_LABELS.get(k, "true regions\n(rule's ceiling)") for k in names]
    acc = [grounding["methods"][k]["accuracy"] * 100 for k in names]
    lo = [a - grounding["methods"][k]["ci95"][0] * 100 for a, k in zip(acc, names, strict=True)]
    hi = [grounding["methods"][k]["ci95"][1] * 100 - a for a, k in zip(acc, names, strict=True)]
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    bars = ax.bar(labels, acc, yerr=[lo, hi], capsize=4, color=[METHOD_COLOURS[k] for k in names])
    if "truth" in names:
        bars[-1].set_hatch("//")
        bars[-1].set_alpha(0.6)
    ax.axhline(grounding["chance"] * 100, ls="--", color="k", lw=1, label="chance (1/3)")
    for b, a, h in zip(bars, acc, hi, strict=True):
        ax.text(b.get_x() + b.get_width() / 2, a + h + 1, f"{a:.0f}%", ha="center", va="bottom")
    ax.set_ylabel("accuracy (%)")
    ax.set_ylim(0, 118)
    ax.set_title(f"Affordance grounding: 1 of 3 tasks, {grounding['images']} held-out images")
    ax.legend(loc="upper right", frameon=False, fontsize=8)
    common.save_figure(fig, path)


def _pct(res) -> str:
    if not res or not res.get("n"):
        return "—"
    lo, hi = res["ci95"]
    return f"{res['accuracy'] * 100:.1f}% [{lo * 100:.0f}, {hi * 100:.0f}] (n={res['n']})"


def markdown(r: dict) -> list[str]:
    g = r["grounding"]
    names = [k for k in ("clip_nn", "slap_ev_frozen", "slap") if k in g["methods"]]
    out = [
        "## Affordance grounding",
        "",
        f"{g['images']} held-out images with an active task; three tasks of the "
        "take per image (the active one and two others, drawn with seed "
        f"{r['seed']}); chance {g['chance'] * 100:.1f}%. SLAP picks the task whose "
        "predicted region is nearest the viewer (smallest d_F to a point region at the camera, "
        "sqrt(|mu|² + 2σ²)); CLIP-NN the highest image-text cosine similarity. The same rule on "
        "the true regions gives the ceiling the rule allows. Accuracy [95% Wilson interval]; "
        "p from a one-sided binomial test against chance.",
        "",
    ]
    rows = []
    for k in [*names, "truth"]:
        m = g["methods"][k]
        rows.append(
            [
                METHOD_LABELS.get(k, "true regions (ceiling)"),
                _pct(m),
                common.fmt_p(m["p_vs_chance"]),
                _pct(m["active_seen"]),
                _pct(m["active_unseen"]),
            ]
        )
    header = ["method", "accuracy", "p vs chance", "active task seen", "active task unseen"]
    return [
        *out,
        common.markdown_table(header, rows),
        "",
        f"![grounding]({r['plots']['grounding']})",
        "",
    ]
