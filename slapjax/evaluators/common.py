"""What every evaluator shares: the pair cells, summaries and tests, method names, figures.

Metrics are pure numpy functions over arrays; the Fréchet distance is
`slapjax.regions.frechet_distance_np`, the numpy twin of the training loss.
"""

from __future__ import annotations

import numpy as np
from scipy import stats

from slapjax import files, regions

CELLS = {
    # name: (image held out, task seen)
    "unseen_image_unseen_task": (True, False),
    "seen_image_unseen_task": (False, False),
    "unseen_image_seen_task": (True, True),
}
CELL_TITLES = {
    "unseen_image_unseen_task": "unseen image, unseen task",
    "seen_image_unseen_task": "seen image, unseen task",
    "unseen_image_seen_task": "unseen image, seen task",
}

METHOD_LABELS = {
    "clip_nn": "CLIP-NN",
    "slap_ev_frozen": "SLAP (E_V frozen)",
    "slap": "SLAP",
    "slap_modes": "SLAP (mixture)",
    "base": "SLAP (base)",
    "head": "SLAP (FT A)",
    "all": "SLAP (FT all)",
}
METHOD_COLOURS = {
    "clip_nn": "tab:orange",
    "slap_ev_frozen": "tab:green",
    "slap": "tab:blue",
    "slap_modes": "tab:red",
    "truth": "0.6",
    "base": "tab:purple",
    "head": "tab:cyan",
    "all": "tab:blue",
}

# =============================================================================
# Metrics
# =============================================================================


def viewer_distance(mu, sigma) -> np.ndarray:
    """d_F from a region (ego frame) to a point region at the viewer: sqrt(|mu|^2 + 2 sigma^2)."""
    mu = np.asarray(mu, np.float64)
    return regions.frechet_distance_np(mu, sigma, np.zeros_like(mu), 0.0)


def summary(values) -> dict:
    """mean, std (population), median and count of the finite values; NaN when none."""
    v = np.asarray(values, np.float64).ravel()
    v = v[np.isfinite(v)]
    if not len(v):
        return {"mean": float("nan"), "std": float("nan"), "median": float("nan"), "n": 0}
    return {
        "mean": float(v.mean()),
        "std": float(v.std()),
        "median": float(np.median(v)),
        "n": int(len(v)),
    }


def cell_masks(heldout, task_seen, task_mask, rows=None, still=None) -> dict[str, np.ndarray]:
    """[N, T] pair masks of the three cells; `rows` [N] bool restricts the images.

    `still` [N] bool (the records' metadata column): the cells hold only still frames, the
    paper's images, also in a dataset prepared with --images all.
    """
    heldout = np.asarray(heldout, bool)[:, None]
    seen = np.asarray(task_seen, bool)
    base = np.asarray(task_mask, bool)
    if rows is not None:
        base = base & np.asarray(rows, bool)[:, None]
    if still is not None:
        base = base & np.asarray(still, bool)[:, None]
    return {
        name: base & (heldout == image_heldout) & (seen == task_is_seen)
        for name, (image_heldout, task_is_seen) in CELLS.items()
    }


def group_summaries(values, mask, groups) -> dict:
    """{group: summary of values[mask & group]}; `groups` is [N] (per image) or [N, T]."""
    values = np.asarray(values, np.float64)
    mask = np.asarray(mask, bool)
    groups = np.asarray(groups)
    if groups.ndim == 1:
        groups = np.broadcast_to(groups[:, None], mask.shape)
    out = {}
    for g in sorted(set(groups[mask].tolist())):
        out[g] = summary(values[mask & (groups == g)])
    return out


def per_task_means(values, mask, task_index) -> tuple[np.ndarray, np.ndarray]:
    """(task ids, mean of values over each task's pairs), tasks sorted, only tasks with pairs."""
    values = np.asarray(values, np.float64)
    mask = np.asarray(mask, bool)
    ids = np.asarray(task_index)[mask]
    v = values[mask]
    tasks = np.unique(ids)
    means = np.array([v[ids == t].mean() for t in tasks]) if len(tasks) else np.zeros(0)
    return tasks, means


def paired_test(a, b) -> dict:
    """Paired two-sided t-test of a against b (scipy.stats.ttest_rel): t > 0 when a > b."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired_test needs equal shapes, got {a.shape} and {b.shape}")
    n = int(a.size)
    out = {"n": n, "mean_a": float(np.mean(a)) if n else float("nan")}
    out["mean_b"] = float(np.mean(b)) if n else float("nan")
    if n < 2 or np.allclose(a, b):
        return {**out, "t": float("nan"), "dof": max(n - 1, 0), "p": float("nan")}
    res = stats.ttest_rel(a, b)
    return {**out, "t": float(res.statistic), "dof": int(n - 1), "p": float(res.pvalue)}


def accuracy_summary(correct, chance: float) -> dict:
    """Accuracy, a 95% Wilson interval and a binomial test against chance (greater)."""
    correct = np.asarray(correct, bool)
    n, hits = int(correct.size), int(correct.sum())
    if not n:
        nan = float("nan")
        return {"accuracy": nan, "n": 0, "correct": 0, "ci95": [nan, nan], "p_vs_chance": nan}
    ci = stats.binomtest(hits, n).proportion_ci(0.95, method="wilson")
    p = stats.binomtest(hits, n, chance, alternative="greater").pvalue
    return {
        "accuracy": hits / n,
        "n": n,
        "correct": hits,
        "ci95": [float(ci.low), float(ci.high)],
        "p_vs_chance": float(p),
    }


# =============================================================================
# Markdown and figures
# =============================================================================


def fmt_stat(s: dict | None, digits: int = 2) -> str:
    """'0.36 ± 0.30' for a summary (— when empty)."""
    if not s or not s.get("n"):
        return "—"
    return f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f}"


def fmt_p(p) -> str:
    if p is None:
        return "—"
    return "< 0.001" if p < 1e-3 else f"{p:.3f}"


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def pyplot():
    """matplotlib.pyplot on the Agg backend (figures are written to files only)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str) -> None:
    """Every evaluation figure: PNG at 120 dpi, cropped to its content, written atomically."""
    files.atomic_save_figure(fig, path, dpi=120, bbox_inches="tight")
