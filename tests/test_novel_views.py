"""Views a robot has: rendered robot views of a tiny kitchen, their targets and their cells.

A view's target must be its task's region moved into that camera's egocentric frame
(docs/conventions.md: origin at the camera centre, x along the camera's forward axis
levelled onto the ground plane, z up), computed here from the camera matrix by hand;
the poses must keep the rules (free floor, 1 m from every still position, head height,
the demonstrators' pitch, upright); the views are deterministic and read back from
their cache; and `evaluate(only=["localization"])` scores them end to end.
"""

from __future__ import annotations

import json
import os
import pathlib

import jax
import numpy as np
import pytest
from run_fixture import write_run

from data_pipeline import builder, prepare
from data_pipeline.synth import dataset
from slapjax import clip as clip_lib
from slapjax import config as cfg
from slapjax import model
from slapjax.evaluators import novel_views, report
from slapjax.evaluators.methods import Slap
from slapjax.evaluators.records import Embeddings, Records
from slapjax.run import Run
from slapjax.sim import ground_truth, render, robot_views, world

TINY = dict(
    kitchens=1,
    takes_per_kitchen=2,
    seed=11,
    image_size=32,
    fps=10.0,
    keystep_range=(3, 4),
    progress=False,
)
VIEWS = novel_views.VIEWS_PER_KITCHEN  # what evaluate() draws: it reads them from the cache


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """ROOT/egoexo (kitchens and ground truth), ROOT/tfds built from `--images all` scenes."""
    root = tmp_path_factory.mktemp("novel")
    raw = root / "egoexo"
    dataset.generate(raw, **TINY)
    flags = ["--rephrasings", str(raw / "rephrasings.json"), "--image-size", "32"]
    out = ["--out", str(root / "prepared"), "--images", "all"]
    assert prepare.main(["--root", str(raw), *out, *flags]) == 0
    builder.build(root / "prepared", root / "tfds")
    records = Records.load(str(root / "tfds"))
    return root, records, ground_truth.load(str(raw))


@pytest.fixture(scope="module")
def views(data):
    _, records, truth = data
    cache = novel_views.cache_folder(records.data_dir)  # where evaluate() looks
    rows = np.ones(records.n, bool)
    return novel_views.rendered_views(
        records, rows, truth, views_per_kitchen=VIEWS, cache_dir=str(cache)
    ), str(cache)


def test_targets_are_the_regions_in_each_cameras_frame(data, views):
    _, records, truth = data
    nv, _ = views
    (key,) = nv.kitchens
    tasks = [t for t in records.tasks if t["kitchen"] == key]
    assert nv.source == "rendered" and nv.num_views == VIEWS
    assert len(nv.view) == VIEWS * len(tasks)
    assert nv.seen.any() and not nv.seen.all()
    poses = novel_views.kitchen_views(records, truth, key, views_per_kitchen=VIEWS).T_world_rgb
    for p in range(len(nv.view)):
        T = poses[nv.view[p]]
        task = records.tasks[nv.task[p]]
        assert task["kitchen"] == key and nv.seen[p] == task["seen"]
        # The ego frame by hand: the camera centre; x the forward axis levelled, z up.
        forward = T[:3, 2]
        x = np.array([forward[0], forward[1], 0.0]) / np.hypot(forward[0], forward[1])
        y = np.cross([0.0, 0.0, 1.0], x)
        d = np.asarray(task["mean"]) - T[:3, 3]
        want = np.array([d @ x, d @ y, d[2]])
        np.testing.assert_allclose(nv.target_mu[p], want, atol=1e-9)
        assert nv.target_sigma[p] == task["sigma"]
    # Every task of the kitchen is a target of every view.
    for v in range(VIEWS):
        assert sorted(nv.task[nv.view == v]) == sorted(t["index"] for t in tasks)


def test_poses_keep_the_rules(data, views):
    _, records, truth = data
    nv, _ = views
    (key,) = nv.kitchens
    kitchen = truth.kitchens[key]
    T = novel_views.kitchen_views(records, truth, key, views_per_kitchen=VIEWS).T_world_rgb
    still = records.meta["position"][records.meta["still"]][:, :2]
    stands = [s["spot"] for t in truth.raw["kitchens"][key]["takes"].values() for s in t["stands"]]
    for pose in T:
        xy = pose[:2, 3]
        for far_from in (still, np.asarray(stands)[:, :2], kitchen.start[None]):
            assert np.linalg.norm(far_from - xy, axis=-1).min() >= robot_views.MIN_DISTANCE
        j, i = (xy // world.GRID_RESOLUTION).astype(int)[::-1]
        assert kitchen.walkable()[j, i]
        assert pose[2, 3] == pytest.approx(truth.heights[key])
        pitch = np.arcsin(-pose[2, 2])
        assert robot_views.PITCH_RANGE[0] <= pitch <= robot_views.PITCH_RANGE[1]
        assert abs(pose[2, 0]) < 1e-12  # upright: the image's x axis is level
    # Some of the moving frames of the dataset would be in view here; none of the still ones.
    assert (~records.meta["still"]).any()


def test_views_are_deterministic_and_cached(data, views, tmp_path, monkeypatch):
    _, records, truth = data
    nv, cache = views
    (key,) = nv.kitchens
    again = novel_views.kitchen_views(records, truth, key, views_per_kitchen=VIEWS)
    first = novel_views.kitchen_views(records, truth, key, views_per_kitchen=VIEWS, cache_dir=cache)
    np.testing.assert_array_equal(again.T_world_rgb, first.T_world_rgb)
    np.testing.assert_array_equal(again.images, first.images)
    assert len(os.listdir(cache)) == 1
    # Read back without rendering, and the renderer's own image of a pose.
    monkeypatch.setattr(robot_views, "robot_views", lambda *a, **k: pytest.fail("rendered"))
    cached = novel_views.kitchen_views(
        records, truth, key, views_per_kitchen=VIEWS, cache_dir=cache
    )
    np.testing.assert_array_equal(cached.images, first.images)
    kitchen = truth.kitchens[key]
    rendered, _ = render.render_frames(kitchen, cached.T_world_rgb, 32, cull=False)
    np.testing.assert_array_equal(rendered, cached.images)  # the same program: the same bits
    # Culling drops only boxes out of view: the same images, up to rounding.
    culled, _ = render.render_frames(kitchen, cached.T_world_rgb, 32)
    assert np.abs(culled.astype(int) - cached.images).mean() < 0.5
    # Another seed, other views.
    monkeypatch.undo()
    other = novel_views.kitchen_views(records, truth, key, views_per_kitchen=VIEWS, seed=1)
    assert not np.allclose(other.T_world_rgb, first.T_world_rgb)


def test_cells_and_tests_from_given_predictions(views):
    nv, _ = views
    # CLIP-NN 0.5, 0.6 or 0.7 m off on the ground plane, by task.
    off = 0.5 + 0.1 * (nv.task % 3)
    shift = off[:, None] * np.array([0.6, -0.8, 0.0])
    preds = {
        "slap": (nv.target_mu, nv.target_sigma),
        "clip_nn": (nv.target_mu + shift, nv.target_sigma),
    }
    out = novel_views.cells(nv, novel_views.errors(nv, preds))
    for cell, seen in novel_views.CELLS.items():
        n = int((nv.seen == seen).sum())
        assert out["cells"][cell]["slap"] == {"mean": 0.0, "std": 0.0, "median": 0.0, "n": n}
        m = nv.seen == seen
        assert out["cells"][cell]["clip_nn"]["mean"] == pytest.approx(off[m].mean())
        test = out["tests"][cell]["clip_nn_vs_slap"]
        tasks = np.unique(nv.task[m])
        assert test["n"] == len(tasks)
        want = np.mean([off[m][nv.task[m] == t].mean() for t in tasks])
        assert test["mean_a"] == pytest.approx(want) and test["mean_b"] == 0.0
    assert out["source"] == "rendered" and out["views"] == VIEWS


def test_moving_frames_are_the_source_without_a_renderer(data):
    _, records, _ = data
    rows = np.ones(records.n, bool)
    nv = novel_views.view_set(records, rows, None)
    meta = records.meta
    held_moving = np.flatnonzero(meta["heldout"] & ~meta["still"])
    assert nv.source == "moving_frames" and list(nv.rows) == list(held_moving)
    assert len(nv.view) == int(meta["task_mask"][held_moving].sum())
    r, s = nv.rows[nv.view], nv.slot
    np.testing.assert_array_equal(nv.target_mu, meta["target_mean"][r, s])
    np.testing.assert_array_equal(nv.task, meta["task_index"][r, s])
    # A dataset of still frames only and no renderer: no source.
    still_only = Records(
        records.data_dir, dict(meta, still=np.ones(records.n, bool)), records.table
    )
    assert novel_views.view_set(still_only, rows, None).source == "none"


def test_evaluate_only_localization_scores_the_robot_views(data, views, tmp_path):
    root, records, _ = data
    clip_config = clip_lib.preset("tiny")
    clip = clip_lib.init_params(clip_config, jax.random.key(0))
    clip_lib.save_hf(clip_config, clip, tmp_path / "clip")
    config = cfg.load_experiment(
        "smoke", None, [f"data.dir={root / 'tfds'}", f"clip.init={tmp_path / 'clip'}"]
    )
    head = model.head_from_config(config)
    x = np.zeros((1, clip_config.projection_dim), np.float32)
    h = head.init(jax.random.key(1), x, x[:, None])["params"]
    params = {"clip": jax.tree.map(np.asarray, clip), "head": jax.tree.map(np.asarray, h)}
    workdir = write_run(tmp_path / "run", config, clip_config, {0: params})
    got = report.evaluate(workdir, only=["localization"], progress=False)
    assert not os.path.exists(os.path.join(workdir, "report.json"))
    on_disk = json.loads(pathlib.Path(workdir, "report_localization.json").read_text())
    assert on_disk["sections"] == ["localization"] and "grounding" not in on_disk
    loc = on_disk["localization"]
    nv = loc["novel_view"]
    views, _ = views
    assert nv["source"] == "rendered" and nv["views"] == views.num_views
    for cell, seen in novel_views.CELLS.items():
        n = int((views.seen == seen).sum())
        assert loc["cells"][cell]["slap"]["n"] == loc["cells"][cell]["clip_nn"]["n"] == n
        assert "clip_nn_vs_slap" in nv["tests"][cell]
    assert set(loc["cells"]) >= {"unseen_image_unseen_task", *novel_views.CELLS}
    assert got["localization"]["cells"] == loc["cells"]
    md = pathlib.Path(workdir, "report_localization.md").read_text()
    assert "robot's view, unseen task" in md and "Source: robot views rendered" in md
    # SLAP on a view is the run applied to the rendered image by hand.
    run = Run.from_workdir(workdir)
    texts = [records.tasks[t]["description"] for t in views.task[views.view == 0]]
    mu, sigma = run.predict(views.images[:1], texts)
    mine = novel_views.predict(Slap(run), views, Embeddings(records, progress=False), records)
    np.testing.assert_allclose(mine[0][views.view == 0], mu[0], atol=1e-4)
    np.testing.assert_allclose(mine[1][views.view == 0], sigma[0], atol=1e-4)
    with pytest.raises(ValueError, match="unknown section"):
        report.evaluate(workdir, only=["tables"], progress=False)
