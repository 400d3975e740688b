"""Why SLAP fails from a robot's own views: the novel-view cells taken apart (issue 25).

    python -m experiments.novel_view_diagnosis --workdir runs/synthetic \
        [--data-dir DIR] [--ground-truth FILE] [--clip DIR] [--out DIR] [--cache DIR]

Reads a trained run and its dataset (nothing is trained or written into either) and
writes OUT/diagnosis.json and OUT/diagnosis.png:

* where the error comes from on the rendered robot views (`novel_views`): split by
  whether the task's station is in the camera's field of view, by the distance from
  the view to the task's region, by the region's bearing from the heading and by pitch;
* what SLAP answers: its ego-frame means against the truth (correlation per axis), the
  "typical region" predictor (each task's mean target over the kitchen's training images,
  in ego coordinates), and the nearest training image in SLAP's own E_V: SLAP answers
  roughly what that image's target was, so the distance between the view and the pose of
  its nearest training image is the error of SLAP's implicit self-localisation;
* what CLIP-NN does: its prediction depends on the task only (the take's best still
  frame for the text, placed with the view's true pose), so its error is the same from any
  view;
* whether sigma says anything: predicted sigma against the error on held-out still frames,
  held-out moving frames and robot views;
* which signals a fusion could trust per view (Spearman with the error): the predicted
  mean in the field of view, the image-text similarity of the run's own towers, the
  similarity to the nearest training image.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np
from scipy import stats

from slapjax import files, geometry, regions
from slapjax.evaluators import common, novel_views
from slapjax.evaluators.methods import ClipNN, Slap
from slapjax.evaluators.records import Embeddings, Records
from slapjax.selection import Selection
from slapjax.sim import ground_truth as gt_lib
from slapjax.sim import render

HALF_FOV = np.deg2rad(render.FOV_DEG) / 2


def _median(x) -> float | None:
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if len(x) else None


def _split(err, groups: dict) -> dict:
    """{group: {n, median, mean}} of err over boolean masks."""
    out = {}
    for name, m in groups.items():
        e = np.asarray(err)[np.asarray(m, bool)]
        out[name] = {
            "n": int(len(e)),
            "median": _median(e),
            "mean": float(np.mean(e)) if len(e) else None,
        }
    return out


def _spearman(a, b) -> float | None:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3:
        return None
    return float(stats.spearmanr(a[ok], b[ok]).statistic)


def task_station(kitchen, world_mean) -> str:
    """The station whose standing spot is nearest a task region's mean (its station)."""
    names = list(kitchen.stations)
    d = [np.linalg.norm(np.asarray(kitchen.stations[n].stand)[:2] - world_mean[:2]) for n in names]
    return names[int(np.argmin(d))]


def in_image(T_world_rgb, point) -> bool:
    """Whether a world point projects into the square 90-degree image (in front of it)."""
    R, t = T_world_rgb[:3, :3], T_world_rgb[:3, 3]
    p = R.T @ (np.asarray(point, np.float64) - t)
    if p[2] <= 0.05:
        return False
    return bool(abs(p[0] / p[2]) <= 1 and abs(p[1] / p[2]) <= 1)


def station_visible(kitchen, station: str, T) -> bool:
    """Whether any of the station's box corners or its top centre is in the image."""
    s = kitchen.stations[station]
    lo, hi = np.asarray(s.footprint_lo), np.asarray(s.footprint_hi)
    pts = [np.r_[(lo + hi) / 2, s.height]]
    pts += [np.r_[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (0.2, s.height)]
    return any(in_image(T, p) for p in pts)


def pitch_of(T) -> float:
    """Downward pitch (rad) of an upright camera pose."""
    return float(-np.arcsin(np.clip(T[2, 2], -1, 1)))


def view_poses(records, truth, views, cache_dir) -> np.ndarray:
    """T_world_rgb [V, 4, 4] of the rendered views, in `views`' order (read from the cache)."""
    parts = [
        novel_views.kitchen_views(records, truth, key, cache_dir=cache_dir).T_world_rgb
        for key in views.kitchens
    ]
    return np.concatenate(parts)


def heldout_frames(slap, emb, records, test_rows):
    """Per pair of the held-out test records: (d_F, xy error, sigma, still, row, slot, mu)."""
    pred = slap.grid(emb, records, test_rows)
    meta = records.meta
    rows = np.flatnonzero(np.asarray(test_rows, bool) & np.asarray(meta["heldout"], bool))
    mask = np.asarray(meta["task_mask"], bool)[rows]
    v, slot = np.nonzero(mask)
    r = rows[v]
    mu, sg = pred.mu[r, slot], pred.sigma[r, slot]
    tm = np.asarray(meta["target_mean"][r, slot], np.float64)
    ts = np.asarray(meta["target_sigma"][r, slot], np.float64)
    d = regions.frechet_distance_np(mu, sg, tm, ts)
    xy = np.linalg.norm(mu[:, :2] - tm[:, :2], axis=-1)
    return d, xy, sg, np.asarray(meta["still"], bool)[r], r, slot, mu


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workdir", required=True)
    p.add_argument("--data-dir", default=None)
    p.add_argument("--ground-truth", default=None)
    p.add_argument("--clip", default=None)
    p.add_argument("--out", required=True)
    p.add_argument("--cache", default=None, help="robot-view cache folder (default OUT/views)")
    args = p.parse_args(argv)
    views_cache = args.cache or os.path.join(args.out, "views")
    os.makedirs(views_cache, exist_ok=True)

    slap = Slap.load(args.workdir)
    run = slap.run
    config = run.config
    records = Records.load(args.data_dir or config.data.dir)
    truth = gt_lib.load(args.ground_truth or config.synthetic.root)
    emb = Embeddings(records, progress=False)
    test_rows = records.selected(Selection.from_config(config))
    views = novel_views.rendered_views(records, test_rows, truth, cache_dir=views_cache)
    T = view_poses(records, truth, views, views_cache)
    clip_nn = ClipNN(args.clip or config.clip.init)
    mu_s, sg_s = novel_views.predict(slap, views, emb, records)
    mu_c, sg_c = novel_views.predict(clip_nn, views, emb, records)
    errs = novel_views.errors(views, {"slap": (mu_s, sg_s), "clip_nn": (mu_c, sg_c)})
    e_s, e_c = errs["slap"], errs["clip_nn"]
    tasks = records.tasks
    tgt = views.target_mu
    xy_err = np.linalg.norm(mu_s[:, :2] - tgt[:, :2], axis=-1)

    # --- geometry of each pair ----------------------------------------------------------
    dist = np.linalg.norm(tgt[:, :2], axis=-1)
    bearing = np.arctan2(tgt[:, 1], tgt[:, 0])
    visible = np.zeros(len(e_s), bool)
    any_station = np.zeros(views.num_views, int)
    for v in range(views.num_views):
        k = truth.kitchens[views.kitchen[v]]
        any_station[v] = sum(station_visible(k, s, T[v]) for s in k.stations)
    for i, (v, t) in enumerate(zip(views.view, views.task, strict=True)):
        k = truth.kitchens[views.kitchen[v]]
        visible[i] = station_visible(k, task_station(k, np.asarray(tasks[t]["mean"])), T[v])
    pitch = np.array([pitch_of(t) for t in T])[views.view]
    seen = views.seen
    ab = np.abs(bearing)
    geometry_split = {
        "task_station_in_view": _split(e_s, {"yes": visible, "no": ~visible}),
        "task_station_in_view_seen_tasks": _split(
            e_s, {"yes": visible & seen, "no": ~visible & seen}
        ),
        "distance_m": _split(
            e_s,
            {"<1.5": dist < 1.5, "1.5-3": (dist >= 1.5) & (dist < 3), ">=3": dist >= 3},
        ),
        "bearing": _split(
            e_s,
            {
                "front (<45 deg)": ab < HALF_FOV,
                "side (45-135)": (ab >= HALF_FOV) & (ab < 3 * HALF_FOV),
                "behind (>135)": ab >= 3 * HALF_FOV,
            },
        ),
        "pitch_rad": _split(
            e_s,
            {
                "<0.45": pitch < 0.45,
                "0.45-0.8": (pitch >= 0.45) & (pitch < 0.8),
                ">=0.8": pitch >= 0.8,
            },
        ),
        "stations_in_view": _split(
            e_s,
            {
                "0": any_station[views.view] == 0,
                "1": any_station[views.view] == 1,
                ">=2": any_station[views.view] >= 2,
            },
        ),
        "clip_nn_by_station_in_view": _split(e_c, {"yes": visible, "no": ~visible}),
    }

    # --- what SLAP answers ----------------------------------------------------------------
    meta = records.meta
    train = np.asarray(test_rows, bool) & ~np.asarray(meta["heldout"], bool)
    # Each task's mean ego target over the kitchen's training images (the "typical region").
    tr = np.flatnonzero(train)
    mask = np.asarray(meta["task_mask"], bool)[tr]
    rr, ss = np.nonzero(mask)
    ti = meta["task_index"][tr[rr], ss]
    tmean = np.asarray(meta["target_mean"][tr[rr], ss], np.float64)
    prior = np.full((len(tasks), 3), np.nan)
    for t in np.unique(ti):
        prior[t] = tmean[ti == t].mean(0)
    e_prior = regions.frechet_distance_np(prior[views.task], sg_s, tgt, views.target_sigma)
    corr = {ax: float(np.corrcoef(mu_s[:, i], tgt[:, i])[0, 1]) for i, ax in enumerate(("x", "y"))}
    # Nearest training image in the run's own E_V (same kitchen), and the answer "as if"
    # the robot stood where it was taken.
    e_train = emb.images(run.params["clip"], run.clip_config, train)
    e_view = emb.embed_images(run.params["clip"], run.clip_config, views.images)
    nn_row = np.zeros(views.num_views, int)
    nn_sim = np.zeros(views.num_views)
    for v in range(views.num_views):
        cand = np.flatnonzero(train & (meta["kitchen"] == views.kitchen[v]))
        s = e_train[cand] @ e_view[v]
        nn_row[v], nn_sim[v] = cand[int(np.argmax(s))], float(np.max(s))
    nn_pos = np.asarray(meta["position"][nn_row], np.float64)
    nn_yaw = np.asarray(meta["yaw"][nn_row], np.float64)
    pose_err = np.linalg.norm(nn_pos[:, :2] - views.position[:, :2], axis=-1)
    yaw_err = np.abs(geometry.wrap_angle(nn_yaw - views.yaw))
    world = np.array([tasks[t]["mean"] for t in views.task], np.float64)
    as_if = geometry.world_to_ego(world, nn_pos[views.view], nn_yaw[views.view])
    to_as_if = np.linalg.norm(mu_s[:, :2] - as_if[:, :2], axis=-1)
    # The same on held-out still frames, for contrast.
    ho = np.flatnonzero(np.asarray(test_rows, bool) & np.asarray(meta["heldout"], bool))
    e_ho = emb.images(run.params["clip"], run.clip_config, records.mask(ho))
    ho_pose_err = []
    for r in ho:
        cand = np.flatnonzero(train & (meta["kitchen"] == meta["kitchen"][r]))
        j = cand[int(np.argmax(e_train[cand] @ e_ho[r]))]
        ho_pose_err.append(np.linalg.norm(meta["position"][j][:2] - meta["position"][r][:2]))
    ho_pose_err = np.asarray(ho_pose_err)
    ho_still = np.asarray(meta["still"], bool)[ho]
    answers = {
        "slap_ego_corr_with_truth": corr,
        "slap_pred_distance_median": _median(np.linalg.norm(mu_s[:, :2], axis=-1)),
        "true_distance_median": _median(dist),
        "slap_pred_bearing_in_front_fraction": float(
            np.mean(np.abs(np.arctan2(mu_s[:, 1], mu_s[:, 0])) < HALF_FOV)
        ),
        "true_bearing_in_front_fraction": float(np.mean(ab < HALF_FOV)),
        "typical_region_dF_median": _median(e_prior),
        "slap_dF_median": _median(e_s),
        "slap_to_typical_region_median": _median(
            np.linalg.norm(mu_s[:, :2] - prior[views.task][:, :2], axis=-1)
        ),
        "nn_view_pose_error_median_m": _median(pose_err),
        "nn_view_yaw_error_median_deg": float(np.rad2deg(np.median(yaw_err))),
        "nn_heldout_still_pose_error_median_m": _median(ho_pose_err[ho_still]),
        "nn_heldout_moving_pose_error_median_m": _median(ho_pose_err[~ho_still]),
        "slap_to_nn_answer_median_m": _median(to_as_if),
        "slap_to_truth_median_m": _median(xy_err),
        "dF_by_nn_pose_error": _split(
            e_s,
            {
                "<0.5 m": pose_err[views.view] < 0.5,
                "0.5-1.5 m": (pose_err[views.view] >= 0.5) & (pose_err[views.view] < 1.5),
                ">=1.5 m": pose_err[views.view] >= 1.5,
            },
        ),
        "spearman_dF_vs_nn_pose_error": _spearman(e_s, pose_err[views.view]),
    }

    # --- CLIP-NN --------------------------------------------------------------------------
    clip_world, _ = clip_nn.task_regions(emb, records)
    clip_world_err = np.linalg.norm(clip_world[views.task, :2] - world[:, :2], axis=-1)
    clip = {
        "dF_median": _median(e_c),
        "world_error_median_m": _median(clip_world_err),
        "best_frame_is_still": True,
        "note": "the prediction depends on the task only; the view's true pose places it",
        "spearman_dF_vs_station_in_view": _spearman(e_c, visible.astype(float)),
    }

    # --- sigma, and SLAP given the poses ---------------------------------------------------
    d_ho, xy_ho, sg_ho, still_ho, r_ho, slot_ho, mu_ho = heldout_frames(
        slap, emb, records, test_rows
    )
    # "SLAP with a map": each task's place as SLAP answers it from the kitchen's held-out
    # still frames (moved into the world with their poses, averaged), then placed in the
    # robot's view with the view's true pose, as CLIP-NN is: what SLAP knows of the kitchen
    # without having to localise itself from the robot's view.
    keep = still_ho
    w_ho = geometry.ego_to_world(
        mu_ho[keep],
        np.asarray(meta["position"][r_ho[keep]], np.float64),
        np.asarray(meta["yaw"][r_ho[keep]], np.float64),
    )
    t_ho = meta["task_index"][r_ho[keep], slot_ho[keep]]
    slap_map = np.full((len(tasks), 3), np.nan)
    for t in np.unique(t_ho):
        slap_map[t] = w_ho[t_ho == t].mean(0)
    m_map, _ = regions.region_to_ego(
        slap_map[views.task], sg_s, views.position[views.view], views.yaw[views.view]
    )
    e_map = regions.frechet_distance_np(m_map, sg_s, tgt, views.target_sigma)
    clip["slap_with_map_dF_median_seen"] = _median(e_map[seen])
    clip["slap_with_map_dF_median_unseen"] = _median(e_map[~seen])
    clip["clip_nn_dF_median_seen"] = _median(e_c[seen])
    clip["clip_nn_dF_median_unseen"] = _median(e_c[~seen])

    def calib(xy, sg):
        return {
            "n": int(len(xy)),
            "sigma_median": _median(sg),
            "sigma_p90": float(np.percentile(sg, 90)) if len(sg) else None,
            "xy_error_median": _median(xy),
            "error_over_sigma_median": _median(xy / sg),
            "within_2sigma": float(np.mean(xy <= 2 * sg)) if len(xy) else None,
            "spearman_sigma_error": _spearman(sg, xy),
        }

    sigma = {
        "heldout_still": calib(xy_ho[still_ho], sg_ho[still_ho]),
        "heldout_moving": calib(xy_ho[~still_ho], sg_ho[~still_ho]),
        "robot_views": calib(xy_err, sg_s),
        "train_target_sigma_median": _median(
            np.asarray(meta["target_sigma"], np.float64)[np.asarray(meta["task_mask"], bool)]
        ),
    }

    # --- per-view signals a fusion could use ------------------------------------------------
    e_txt = emb.texts(run.params["clip"], run.clip_config, [t["description"] for t in tasks])
    sim = np.sum(e_view[views.view] * e_txt[views.task], axis=-1)
    pred_front = np.abs(np.arctan2(mu_s[:, 1], mu_s[:, 0])) < HALF_FOV
    pred_near = np.linalg.norm(mu_s[:, :2], axis=-1) < 0.5
    good = xy_err < 0.5
    signals = {
        "pred_mean_in_view": _split(e_s, {"yes": pred_front, "no": ~pred_front}),
        "pred_mean_in_view_or_near": _split(
            e_s, {"yes": pred_front | pred_near, "no": ~(pred_front | pred_near)}
        ),
        "spearman_dF_vs_text_similarity": _spearman(e_s, sim),
        "spearman_dF_vs_nn_similarity": _spearman(e_s, nn_sim[views.view]),
        "spearman_dF_vs_sigma": _spearman(e_s, sg_s),
        "good_rate_(xy<0.5m)": float(np.mean(good)),
    }

    out = {
        "run": os.path.abspath(args.workdir),
        "views": int(views.num_views),
        "pairs": int(len(e_s)),
        "seen_pairs": int(seen.sum()),
        "cells_dF_median": {
            "slap_seen": _median(e_s[seen]),
            "slap_unseen": _median(e_s[~seen]),
            "clip_nn_seen": _median(e_c[seen]),
            "clip_nn_unseen": _median(e_c[~seen]),
        },
        "geometry": geometry_split,
        "answers": answers,
        "clip_nn": clip,
        "sigma": sigma,
        "signals": signals,
    }
    os.makedirs(args.out, exist_ok=True)
    files.atomic_write_text(os.path.join(args.out, "diagnosis.json"), json.dumps(out, indent=1))
    np.savez(
        os.path.join(args.out, "pairs.npz"),
        e_s=e_s, e_c=e_c, xy_err=xy_err, dist=dist, bearing=bearing, visible=visible,
        pitch=pitch, seen=seen, view=views.view, task=views.task, mu_s=mu_s, sg_s=sg_s,
        tgt=tgt, prior=prior[views.task], nn_row=nn_row, nn_sim=nn_sim, pose_err=pose_err,
        sim=sim, clip_best=clip_nn.best_rows[views.task], T=T,
    )  # fmt: skip
    _figure(
        views,
        records,
        e_s,
        e_c,
        visible,
        dist,
        bearing,
        nn_row,
        clip_nn,
        os.path.join(args.out, "diagnosis.png"),
    )
    print(json.dumps(out, indent=1))
    return 0


def _figure(views, records, e_s, e_c, visible, dist, bearing, nn_row, clip_nn, path):
    """Error against bearing and distance; three views with their nearest training image."""
    plt = common.pyplot()
    fig = plt.figure(figsize=(12, 7))
    ax = fig.add_subplot(2, 3, 1)
    ax.scatter(
        np.rad2deg(np.abs(bearing)), e_s, s=3, alpha=0.3, c=np.where(visible, "tab:blue", "tab:red")
    )
    ax.set_xlabel("|bearing| of the task's region (deg)")
    ax.set_ylabel("SLAP d_F (m)")
    ax.set_title("blue: task's station in view", fontsize=8)
    ax = fig.add_subplot(2, 3, 2)
    ax.scatter(dist, e_s, s=3, alpha=0.3, label="SLAP")
    ax.scatter(dist, e_c, s=3, alpha=0.3, label="CLIP-NN")
    ax.plot([0, dist.max()], [0, dist.max()], "k--", lw=0.8)
    ax.set_xlabel("distance to the task's region (m)")
    ax.legend(fontsize=7)
    ax = fig.add_subplot(2, 3, 3)
    ax.hist([e_s[visible], e_s[~visible]], bins=30, label=["station in view", "not in view"])
    ax.set_xlabel("SLAP d_F (m)")
    ax.legend(fontsize=7)
    # Three views (first three kitchens) and their nearest training images in SLAP's E_V.
    imgs = _record_images(records, nn_row[:: max(1, views.num_views // 3)][:3])
    for j, v in enumerate(range(0, views.num_views, max(1, views.num_views // 3))[:3]):
        ax = fig.add_subplot(2, 6, 7 + 2 * j)
        ax.imshow(views.images[v])
        ax.set_title(f"robot view {views.kitchen[v]}", fontsize=7)
        ax.axis("off")
        ax = fig.add_subplot(2, 6, 8 + 2 * j)
        ax.imshow(imgs[j])
        ax.set_title("nearest training image", fontsize=7)
        ax.axis("off")
    common.save_figure(fig, path)
    plt.close(fig)


def _record_images(records, rows):
    """uint8 images of some records (through the eval loader)."""
    from slapjax import input_pipeline

    want = {int(r): i for i, r in enumerate(rows)}
    out = [None] * len(rows)
    kitchens = sorted(set(records.meta["kitchen"][list(want)].tolist()))
    loader = input_pipeline.make_eval_loader(
        records.data_dir, batch_size=64, kitchens=kitchens, process_index=0, process_count=1
    )
    for batch in loader:
        for k, idx in enumerate(np.asarray(batch["example_index"])):
            if int(idx) in want and batch["valid"][k]:
                out[want[int(idx)]] = np.asarray(batch["image"][k])
        if all(o is not None for o in out):
            break
    return out


if __name__ == "__main__":
    raise SystemExit(main())
