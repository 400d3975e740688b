"""Which way to face (issue 29): the angular error of the predicted heading on Table I's cells.

The true heading of a pair is its task's heading in the image's egocentric frame (the
dataset's `target_heading`: the circular mean of the task's still frames' camera yaw, turned
into the image's frame; pairs whose kappa is 0 have none). Three methods answer one:

* `slap`: the run's own heading (`model.heading`), the mean of its von Mises; for a mixture
  run the heading of its heaviest mode.
* `clip_nn`: the nearest image's heading, the way the camera faced in the still frame CLIP-NN
  picks for the task (`methods.ClipNN.best_rows`), turned into the image's frame.
* `nearest_station` (where the synthetic ground truth knows the stations): stand where SLAP
  says and face the station whose standing spot is nearest, as a person at it faces it.

Per cell and method: the error's median (degrees), the share within 30 degrees and n; a
paired t-test of SLAP against CLIP-NN across tasks (each task's mean error over its pairs,
as Table I's test is) with a Wilcoxon signed-rank test beside it; and the calibration of
SLAP's kappa: the share of true headings inside its central 50% and 90% arcs (a true
heading at angle e from the mean lies inside the central p-arc of vM(0, kappa) when
2 F(|e|; kappa) - 1 <= p, F the von Mises CDF).

A run without a heading, or a dataset without headings, gives the section's reason alone.
"""

from __future__ import annotations

import numpy as np
from scipy import stats

from slapjax import geometry
from slapjax.evaluators import common, maps
from slapjax.evaluators.common import CELL_TITLES
from slapjax.evaluators.records import Context
from slapjax.sim import ground_truth as sim_ground_truth

METHODS = ("slap", "clip_nn", "nearest_station")
LABELS = {"slap": "SLAP", "clip_nn": "CLIP-NN", "nearest_station": "face the nearest station"}
ARCS = (0.5, 0.9)  # the central arcs whose coverage is the calibration
WITHIN_DEG = 30.0


def angular_error_deg(pred, true) -> np.ndarray:
    """|wrap(pred - true)| in degrees, in [0, 180]; NaN where either is NaN."""
    return np.degrees(np.abs(geometry.wrap_angle(np.asarray(pred, np.float64) - true)))


def central_probability(error_rad, kappa) -> np.ndarray:
    """The probability mass of vM(0, kappa) within |error| of its mean: the smallest central
    arc that holds the true heading (inside the p-arc when this is <= p)."""
    e = np.abs(np.asarray(error_rad, np.float64))
    kappa = np.asarray(kappa, np.float64)
    ok = np.isfinite(e) & np.isfinite(kappa)
    out = np.full(e.shape, np.nan)
    # kappa 0 is the uniform distribution: the arc of half-width e holds e / pi.
    flat = ok & (kappa <= 1e-8)
    out[flat] = e[flat] / np.pi
    rest = ok & ~flat
    out[rest] = 2.0 * stats.vonmises.cdf(e[rest], kappa[rest]) - 1.0
    return np.clip(out, 0.0, 1.0)


def slap_headings(ctx: Context) -> tuple[np.ndarray, np.ndarray]:
    """SLAP's (mean [N, T], kappa [N, T]) on the test records' real pairs (NaN elsewhere)."""
    run, records = ctx.methods["slap"].run, ctx.records
    rows = ctx.test_rows
    e_img = ctx.emb.images(run.params["clip"], run.clip_config, rows)
    task_emb = ctx.emb.texts(
        run.params["clip"], run.clip_config, [t["description"] for t in records.tasks]
    )
    mask = np.asarray(records.meta["task_mask"], bool) & np.asarray(rows, bool)[:, None]
    ri, ti = np.nonzero(mask)
    heading = run.pairs_heading(e_img[ri], task_emb[records.meta["task_index"][ri, ti]])
    if run.modes > 1:  # the heaviest mode's
        weights = ctx.preds["slap"].weights[ri, ti]
        heading = heading[np.arange(len(ri)), np.argmax(weights, axis=-1)]
    mean = np.full(mask.shape, np.nan)
    kappa = np.full(mask.shape, np.nan)
    mean[ri, ti] = np.arctan2(heading[:, 1], heading[:, 0])
    kappa[ri, ti] = heading[:, 2]
    return mean, kappa


def clip_nn_headings(ctx: Context) -> np.ndarray:
    """CLIP-NN's heading [N, T]: the camera yaw of the frame it chose for the task, in each
    image's frame."""
    records = ctx.records
    clip_nn = ctx.methods["clip_nn"]
    if getattr(clip_nn, "best_rows", None) is None:
        clip_nn.task_regions(ctx.emb, records)
    world = np.asarray(records.meta["yaw"], np.float64)[clip_nn.best_rows]  # [tasks]
    task = np.asarray(records.meta["task_index"])
    image_yaw = np.asarray(records.meta["yaw"], np.float64)[:, None]
    return geometry.wrap_angle(world[np.clip(task, 0, len(world) - 1)] - image_yaw)


def station_headings(ctx: Context, gt) -> np.ndarray:
    """ "Face the nearest station" [N, T] from SLAP's positions (NaN in kitchens `gt` lacks)."""
    records = ctx.records
    mu = np.asarray(ctx.preds["slap"].mu, np.float64)
    position = np.asarray(records.meta["position"], np.float64)
    yaw = np.asarray(records.meta["yaw"], np.float64)
    out = np.full(mu.shape[:2], np.nan)
    for kitchen in sorted(set(records.meta["kitchen"][ctx.test_rows].tolist())):
        k = gt.kitchens.get(kitchen)
        if k is None or not k.stations:
            continue
        stations = list(k.stations.values())
        stand = np.stack([s.stand for s in stations])  # [S, 2]
        facing = np.array([s.facing_yaw() for s in stations])
        for r in np.flatnonzero(ctx.test_rows & (records.meta["kitchen"] == kitchen)):
            world = geometry.ego_to_world(mu[r], position[r], yaw[r])  # [T, 3]
            d = np.linalg.norm(world[:, None, :2] - stand[None], axis=-1)
            ok = np.isfinite(d).all(axis=-1)
            nearest = np.argmin(np.where(np.isfinite(d), d, np.inf), axis=-1)
            out[r] = np.where(ok, geometry.wrap_angle(facing[nearest] - yaw[r]), np.nan)
    return out


def _cell_entry(errors: np.ndarray) -> dict:
    e = errors[np.isfinite(errors)]
    if not len(e):
        return {"n": 0, "median_deg": float("nan"), "mean_deg": float("nan"), "within_30": None}
    return {
        "n": int(len(e)),
        "median_deg": float(np.median(e)),
        "mean_deg": float(np.mean(e)),
        "within_30": float(np.mean(e <= WITHIN_DEG)),
    }


def _tests(errors: dict, mask, task_index) -> dict:
    """SLAP against CLIP-NN across the tasks of one cell (per-task mean errors)."""
    both = mask & np.isfinite(errors["slap"]) & np.isfinite(errors["clip_nn"])
    _, slap = common.per_task_means(errors["slap"], both, task_index)
    _, nn = common.per_task_means(errors["clip_nn"], both, task_index)
    test = common.paired_test(slap, nn)
    if len(slap) >= 2 and not np.allclose(slap, nn):
        test["wilcoxon_p"] = float(stats.wilcoxon(slap, nn).pvalue)
    else:
        test["wilcoxon_p"] = float("nan")
    return test


def heading_report(records, mask_rows, truth, preds: dict, kappa) -> dict:
    """The section's entry from true headings and each method's [N, T] (NaN: none)."""
    has = np.asarray(truth[..., 1] > 0, bool)
    true = np.asarray(truth[..., 0], np.float64)
    masks = common.cell_masks(
        records.meta["heldout"],
        records.meta["task_seen"],
        records.meta["task_mask"],
        mask_rows,
        records.meta["still"],
    )
    errors = {k: angular_error_deg(p, true) for k, p in preds.items()}
    central = central_probability(np.radians(errors["slap"]), kappa)
    out = {"cells": {}, "tests": {}, "calibration": {}}
    for cell, m in masks.items():
        m = m & has
        out["cells"][cell] = {k: _cell_entry(np.where(m, e, np.nan)) for k, e in errors.items()}
        if "clip_nn" in errors:
            out["tests"][cell] = _tests(errors, m, records.meta["task_index"])
        c = central[m & np.isfinite(central)]
        out["calibration"][cell] = {
            **{
                f"inside_{round(100 * p)}": float(np.mean(c <= p)) if len(c) else None for p in ARCS
            },
            "n": int(len(c)),
            "median_kappa": float(np.median(kappa[m & np.isfinite(kappa)])) if len(c) else None,
        }
    return out


def compute(ctx: Context, report: dict) -> dict:
    records, run = ctx.records, ctx.methods["slap"].run
    if "target_heading" not in records.meta:
        return {"heading": {"reason": "the dataset has no headings (target_heading)"}}
    if not run.heading:
        return {"heading": {"reason": "the run has no heading (model.heading is off)"}}
    ctx.say("heading")
    mean, kappa = slap_headings(ctx)
    preds = {"slap": mean, "clip_nn": clip_nn_headings(ctx)}
    gt_path = ctx.ground_truth or maps.default_ground_truth(ctx.config)
    if gt_path:
        try:
            preds["nearest_station"] = station_headings(ctx, sim_ground_truth.load(gt_path))
        except sim_ground_truth.GroundTruthError as e:
            ctx.say(f"heading: no station rule ({e})")
    truth = np.asarray(records.meta["target_heading"], np.float64)
    entry = heading_report(records, ctx.test_rows, truth, preds, kappa)
    entry["methods"] = list(preds)
    entry["ground_truth"] = gt_path if "nearest_station" in preds else None
    return {"heading": entry}


def plot(ctx: Context, report: dict) -> dict:
    return {}


def markdown(r: dict) -> list[str]:
    h = r.get("heading")
    if not h:
        return []
    out = ["## Which way to face (heading)", ""]
    if "reason" in h:
        return out + [f"Not evaluated: {h['reason']}.", ""]
    out += [
        "Angular error of the predicted heading (degrees; the task's heading in the image's "
        "frame): median, share within 30°, pairs. CLIP-NN faces as the camera did in its "
        "chosen frame; the station rule stands where SLAP says and faces the nearest station.",
        "",
    ]
    methods = h["methods"]
    rows = []
    for cell, per in h["cells"].items():
        row = [CELL_TITLES[cell]]
        for k in methods:
            e = per[k]
            row.append(f"{_num(e['median_deg'])}° / {_pct(e['within_30'])}" if e["n"] else "—")
        row.append(str(per["slap"]["n"]))
        rows.append(row)
    header = ["cell"] + [f"{LABELS[k]} median / ≤30°" for k in methods] + ["pairs"]
    out += [common.markdown_table(header, rows), ""]
    out += [
        "SLAP vs CLIP-NN across tasks (each task's mean error; paired t-test, two-sided, "
        "and Wilcoxon signed-rank):",
        "",
    ]
    rows = [
        [
            CELL_TITLES[cell],
            f"{_num(t['mean_a'])} vs {_num(t['mean_b'])}" if t["n"] else "—",
            str(t["n"]),
            common.fmt_p(t["p"]),
            common.fmt_p(t["wilcoxon_p"]),
        ]
        for cell, t in h["tests"].items()
    ]
    out += [common.markdown_table(["cell", "mean error (°)", "tasks", "p (t)", "p (W)"], rows)]
    out += [
        "",
        "Calibration of kappa: share of true headings inside SLAP's central 50% and 90% arcs.",
        "",
    ]
    rows = [
        [
            CELL_TITLES[cell],
            _pct(c["inside_50"]),
            _pct(c["inside_90"]),
            _num(c["median_kappa"]),
            str(c["n"]),
        ]
        for cell, c in h["calibration"].items()
    ]
    out += [common.markdown_table(["cell", "in 50% arc", "in 90% arc", "median κ", "pairs"], rows)]
    return out + [""]


def _pct(x) -> str:
    return "—" if x is None else f"{100 * x:.0f}%"


def _num(x) -> str:
    return "—" if x is None or not np.isfinite(x) else f"{x:.1f}"
