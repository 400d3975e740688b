"""The report's section on tasks done in more than one place (slapjax.evaluators.modes).

Metrics on hand-made predictions with known answers, then `evaluate()` on a tiny dataset
whose scenes have two-mode tasks, with a K = 1 run and a K = 3 run (random parameters).
"""

import copy
import json
import os
import pathlib

import jax
import numpy as np
import pytest
import scene_fixture
from modes_fixture import two_mode_records
from run_fixture import write_run

from data_pipeline import builder
from slapjax import clip as clip_lib
from slapjax import config as cfg
from slapjax import evaluate as ev
from slapjax import model
from slapjax.evaluators import common, maps, report
from slapjax.evaluators import modes as mm
from slapjax.evaluators.methods import Prediction
from slapjax.evaluators.records import Records

# ----------------------------------------------------------------------------
# Metrics with known answers
# ----------------------------------------------------------------------------


def test_coverage_counts_modes_from_the_weight_threshold():
    true_mu = np.array([[[0.0, 0.0, 1.5], [2.0, 0.0, 1.5], [9.0, 9.0, 9.0]]])
    true_mask = np.array([[True, True, False]])
    # A heavy mode near the first true mode, a light one right on the second (ignored: weight
    # 0.1 < 0.2) and one of weight 0.2 at 0.3 m from it (counts: the threshold is inclusive).
    pred_w = np.array([[0.7, 0.1, 0.2]])
    pred_mu = np.array([[[0.1, 0.0, 1.0], [2.0, 0.0, 1.5], [2.0, 0.3, 3.0]]])
    d = mm.coverage(pred_w, pred_mu, true_mu, true_mask)
    np.testing.assert_allclose(d[0, :2], [0.1, 0.3])  # ground plane: z is ignored
    assert np.isnan(d[0, 2])  # a padding true mode
    # The heaviest predicted mode always counts, even under the threshold.
    d = mm.coverage(np.array([[0.15, 0.1]]), pred_mu[:, :2], true_mu[:, :1], true_mask[:, :1])
    np.testing.assert_allclose(d, [[0.1]])
    # K = 1: the one region covers every true mode at its distance.
    d = mm.coverage(np.ones((1, 1)), np.zeros((1, 1, 3)), true_mu[:, :2], true_mask[:, :2])
    np.testing.assert_allclose(d, [[0.0, 2.0]])


def test_far_from_every_mode_by_hand():
    true_mu = np.array([[0.0, 0.0, 1.5], [2.0, 0.0, 1.5], [1.0, 0.0, 1.5]])
    true_sigma = np.array([0.1, 0.2, 5.0])
    mask = np.array([True, True, False])  # the wide third mode is padding
    means = np.array([[1.0, 0.0, 1.5], [1.65, 0.0, 0.0], [0.0, 0.21, 1.5], [0.0, 0.19, 1.5]])
    far = mm.far_from_every_mode(means, true_mu[None], true_sigma[None], mask[None])
    # Midway: > 2 sigma from both; 0.35 m from the second (2 sigma = 0.4); 0.21 vs 0.2.
    assert far.tolist() == [True, False, True, False]
    # With a 0.3 m floor the third (0.21 m off) is near too; the midpoint (1 m) stays far.
    far = mm.far_from_every_mode(means, true_mu[None], true_sigma[None], mask[None], floor=0.3)
    assert far.tolist() == [True, False, False, False]


def test_in_obstacle_reads_the_free_grid_and_the_room():
    free = np.ones((4, 6), bool)  # 6 x 4 cells of 0.5 m: a 3 m x 2 m room
    free[1, 2] = False  # the cell [1.0, 1.5) x [0.5, 1.0)
    points = np.array([[1.2, 0.7, 1.5], [0.2, 0.2, 1.5], [3.1, 1.0, 1.5], [1.0, -0.1, 1.5]])
    assert mm.in_obstacle(points, free, 0.5).tolist() == [True, False, True, True]


def test_pair_metrics_of_the_truth_and_of_the_mean_between():
    records = two_mode_records()
    ri, ti = np.arange(3), np.zeros(3, np.int64)
    # K = 1 at the midpoint, where nobody stood: MW2 = sqrt(0.5 * 1 + 0.5 * 1) = 1.
    mid = Prediction(np.tile([0.0, 0.0, 1.5], (3, 1, 1)), np.full((3, 1), 0.1))
    m = mm.pair_metrics(mid, records, ri, ti)
    np.testing.assert_allclose(m["mw2"], 1.0)
    assert m["dead"].all() and m["dead_moments"].all()
    np.testing.assert_allclose(m["coverage"][:, :2], 1.0)
    # The true mixture itself (in another order, with a light third mode on the first).
    w = np.tile([[0.5, 0.5, 0.0]], (3, 1, 1))
    mu = np.tile([[[1.0, 0.0, 1.5], [-1.0, 0.0, 1.5], [-1.0, 0.0, 1.5]]], (3, 1, 1, 1))
    sigma = np.full((3, 1, 3), 0.1)
    mean = np.tile([0.0, 0.0, 1.5], (3, 1, 1))
    truth = Prediction(mean, np.full((3, 1), 0.7), weights=w, mode_mu=mu, mode_sigma=sigma)
    m = mm.pair_metrics(truth, records, ri, ti)
    np.testing.assert_allclose(m["mw2"], 0.0, atol=1e-9)
    np.testing.assert_allclose(m["coverage"][:, :2], 0.0)
    # Sent to its heaviest mode: alive; its moments' mean lies between the modes: dead.
    assert not m["dead"].any() and m["dead_moments"].all()
    # With an obstacle where the heaviest mode is (ego = world here: origin 0, yaw 0).
    free = np.ones((40, 40), bool)
    free[:, 20:] = False  # x >= 1.0 m (the grid starts at 0, so x = -1 is outside the room)
    m = mm.pair_metrics(truth, records, ri, ti, {"k/1": (free, 0.05)})
    assert m["dead"].all() and m["checked"].all() and not m["far"].any()
    # Seen from (1, 2) facing +y, the heaviest mode (ego x = 1) is at world (1, 3).
    records.meta["position"][:] = [1.0, 2.0, 0.0]
    records.meta["yaw"][:] = np.pi / 2
    free = np.ones((100, 100), bool)
    free[60, 20] = False  # the cell [1.0, 1.05) x [3.0, 3.05)
    m = mm.pair_metrics(truth, records, ri, ti, {"k/1": (free, 0.05)})
    assert m["obstacle"].all()
    free[60, 20], free[59, 20] = True, False  # the cell below it
    assert not mm.pair_metrics(truth, records, ri, ti, {"k/1": (free, 0.05)})["dead"].any()


def test_compare_paired_test_over_tasks_and_old_datasets():
    records = two_mode_records()
    mid = Prediction(np.tile([0.0, 0.0, 1.5], (3, 1, 1)), np.full((3, 1), 0.1))
    w = np.tile([[0.5, 0.5]], (3, 1, 1))
    mu = np.tile([[[1.0, 0.0, 1.5], [-1.0, 0.0, 1.5]]], (3, 1, 1, 1))
    near = Prediction(mid.mu, mid.sigma, weights=w, mode_mu=mu, mode_sigma=np.full((3, 1, 2), 0.1))
    rows = np.ones(3, bool)
    entry = mm.compare(records, {"slap": mid, "slap_modes": near}, rows)
    multi = entry["multi_mode"]
    assert multi["pairs"] == 3 and multi["tasks"] == 1  # the three cells' pairs: all three
    assert multi["all"]["slap"]["mw2"]["mean"] == pytest.approx(1.0)
    assert multi["all"]["slap_modes"]["mw2"]["mean"] == pytest.approx(0.0, abs=1e-9)
    assert multi["all"]["slap"]["dead_mean"] == 1.0 and multi["all"]["slap_modes"]["dead_mean"] == 0
    assert multi["all"]["slap_modes"]["covered_share"] == 1.0
    assert multi["tests"]["mw2"]["n"] == 1  # one task: no t statistic
    assert entry["single_mode"]["pairs"] == 0
    # The same data as an old dataset (no target_modes): every task has its one mode.
    old = Records("unused", {k: v for k, v in records.meta.items() if "mode" not in k}, {})
    w, mu, sigma, mask = old.true_modes()
    assert w.shape == (3, 1, 1) and mask.all()
    np.testing.assert_array_equal(mu[:, :, 0], records.meta["target_mean"])
    entry = mm.compare(old, {"slap": mid, "slap_modes": near}, rows)
    assert entry["multi_mode"]["pairs"] == 0 and entry["single_mode"]["pairs"] == 3
    assert not entry["dataset_has_modes"]
    s1 = entry["single_mode"]["cells"]["unseen_image_unseen_task"]["slap"]
    assert s1["n"] == 2 and s1["mean"] == pytest.approx(np.sqrt(2) * (np.sqrt(0.51) - 0.1))


# ----------------------------------------------------------------------------
# evaluate() on a tiny dataset with two-mode tasks
# ----------------------------------------------------------------------------


def add_modes(prepared: pathlib.Path) -> dict:
    """Gives tasks 0 and 2 of every scene two modes, 0.8 m and 1.2 m either side of the mean.

    With the fixture's splits both kinds of task are then seen and unseen somewhere.
    """
    two = {}
    for path in sorted(prepared.glob("scenes/*/scene.json")):
        scene = json.loads(path.read_text())
        for task in scene["tasks"][0:3:2]:
            m = np.asarray(task["mean"])
            task["modes"] = [
                {"weight": w, "mean": (m + [dx, 0.0, 0.0]).tolist(), "sigma": task["sigma"]}
                for w, dx in ((0.6, -0.8), (0.4, 1.2))
            ]
            two[task["description"]] = task["modes"]
        path.write_text(json.dumps(scene))
    return two


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("modes_eval")
    scene_fixture.write_scenes(root / "prepared")
    two = add_modes(root / "prepared")
    assert builder.main(["--data", str(root / "prepared"), "--out", str(root / "tfds")]) == 0
    clip_config = clip_lib.preset("tiny")
    pretrained = jax.tree.map(np.asarray, clip_lib.init_params(clip_config, jax.random.key(3)))
    clip_lib.save_hf(clip_config, pretrained, root / "clip")
    common_args = [f"data.dir={root / 'tfds'}", f"clip.init={root / 'clip'}"]
    x = np.zeros((1, clip_config.projection_dim), np.float32)
    runs = {}
    for name, extra in (("slap", []), ("slap_modes", ["model.modes=3"])):
        config = cfg.load_experiment("smoke", None, [*common_args, *extra])
        head = model.head_from_config(config).init(jax.random.key(len(runs)), x, x[:, None])
        params = {"clip": pretrained, "head": jax.tree.map(np.asarray, head["params"])}
        runs[name] = write_run(root / "runs" / name, config, clip_config, {0: params})
    return {"root": root, "two": two, **runs}


@pytest.fixture(scope="module")
def both(setup):
    return ev.evaluate(setup["slap"], modes=setup["slap_modes"], progress=False)


def test_the_section_compares_the_runs_on_the_two_mode_tasks(setup, both):
    entry = json.load(open(os.path.join(setup["slap"], "report.json")))["modes"]
    assert entry == both["modes"]
    assert entry["runs"]["slap"]["modes"] == 1 and entry["runs"]["slap_modes"]["modes"] == 3
    multi = entry["multi_mode"]
    # Every test pair of a two-mode task, in the three cells.
    records = Records.load(str(setup["root"] / "tfds"))
    counts = records.mode_counts()
    cells = common.cell_masks(
        records.meta["heldout"], records.meta["task_seen"], records.meta["task_mask"]
    )
    in_cells = np.any(list(cells.values()), axis=0)
    assert multi["pairs"] == int((in_cells & (counts == 2)).sum()) > 0
    assert counts.max() == 2 and records.has_modes
    for name in ("slap", "slap_modes"):
        s = multi["all"][name]
        assert s["pairs"] == multi["pairs"] and np.isfinite(s["mw2"]["mean"])
        assert 0 <= s["dead_mean"] <= 1 and s["coverage"]["n"] == 2 * multi["pairs"]
        assert s["dead_in_obstacle"] is None  # no synthetic ground truth here
    assert set(multi["tests"]) == {"mw2", "dead_mean", "dead_moment_mean"}
    assert multi["tests"]["mw2"]["n"] == multi["tasks"]
    single = entry["single_mode"]
    assert single["pairs"] == int((in_cells & (counts == 1)).sum()) > 0
    s1 = single["cells"][mm.MAIN]["slap"]
    assert s1["n"] > 0 and multi["cells"][mm.MAIN]["slap"]["pairs"] > 0
    change = single["cells"][mm.MAIN]["slap_modes"]["mean"] / s1["mean"] - 1
    assert single["relative_change"][mm.MAIN] == pytest.approx(change)
    assert single["within_5_percent"] == (change <= 0.05)
    every = all(v <= 0.05 for v in single["relative_change"].values())
    assert single["within_5_percent_every_cell"] == every
    # Table I's K = 1 numbers are the same pairs' d_F: the single-mode cell is a subset.
    assert s1["n"] <= both["localization"]["cells"][mm.MAIN]["slap"]["n"]
    line = mm.headline(entry)
    assert "MW2 SLAP (K=1)" in line and "vs SLAP (K=3)" in line and "single-mode d_F" in line
    md = open(os.path.join(setup["slap"], "report.md")).read()
    assert "## Tasks done in more than one place" in md and "Paired t-test over the" in md
    for f in (both["plots"]["modes"], both["plots"]["modes_map"]["file"]):
        assert os.path.getsize(os.path.join(setup["slap"], f)) > 1000, f


def test_a_mixture_run_predicts_modes_whose_moments_are_its_regions(setup):
    slap = ev.Slap.load(setup["slap_modes"])
    records = Records.load(str(setup["root"] / "tfds"))
    emb = ev.Embeddings(records, progress=False)
    rows = records.rows()
    pred = slap.grid(emb, records, rows)
    assert slap.modes == 3 and pred.weights.shape == pred.mu.shape[:2] + (3,)
    real = records.meta["task_mask"]
    np.testing.assert_allclose(pred.weights[real].sum(-1), 1.0, atol=1e-5)
    from slapjax import regions

    mean, sigma = regions.mixture_moments(pred.weights, pred.mode_mu, pred.mode_sigma)
    np.testing.assert_allclose(pred.mu[real], mean[real], atol=1e-5)
    np.testing.assert_allclose(pred.sigma[real], sigma[real], atol=1e-5)
    k1 = ev.Slap.load(setup["slap"]).grid(emb, records, rows)
    assert k1.weights is None and k1.modes()[0].shape == k1.mu.shape[:2] + (1,)


def test_without_a_mixture_run_the_report_is_as_before(setup, both, monkeypatch):
    alone = ev.evaluate(setup["slap"], progress=False)
    # The unimodal run's own numbers on the two-mode tasks, nothing compared.
    assert set(alone["modes"]["runs"]) == {"slap"}
    assert alone["modes"]["multi_mode"]["all"]["slap"] == both["modes"]["multi_mode"]["all"]["slap"]
    assert alone["modes"]["multi_mode"]["tests"] == {}
    assert "within_5_percent" not in alone["modes"]["single_mode"]
    md = open(os.path.join(setup["slap"], "report.md")).read()
    assert "No mixture run given" in md
    # Every other key is what the report held before the section existed.
    monkeypatch.setattr(report, "SECTIONS", tuple(s for s in report.SECTIONS if s is not mm))
    before = ev.evaluate(setup["slap"], progress=False)
    after = {k: v for k, v in alone.items() if k != "modes"}
    after["plots"] = {k: v for k, v in alone["plots"].items() if not k.startswith("modes")}
    assert {**after, "seconds": 0} == {**before, "seconds": 0}


def test_the_section_is_skipped_on_single_mode_data(setup, monkeypatch):
    real = Records.load

    def single_only(data_dir):
        records = real(data_dir)
        meta = {k: v for k, v in records.meta.items() if not k.startswith("target_mode")}
        return Records(records.data_dir, meta, records.table)

    monkeypatch.setattr(report.Records, "load", staticmethod(single_only))
    r = ev.evaluate(setup["slap"], progress=False)
    assert "skipped" in r["modes"] and "target_modes" in r["modes"]["skipped"]
    assert not any(k.startswith("modes") for k in r["plots"])
    md = open(os.path.join(setup["slap"], "report.md")).read()
    assert "Skipped: no mixture run" in md


# ----------------------------------------------------------------------------
# Maps: every mode of a mixture, K = 1 as before
# ----------------------------------------------------------------------------


def captured_map(monkeypatch, panels):
    """The figure `maps.draw` makes of `panels`, kept instead of written."""
    figures = []
    monkeypatch.setattr(common, "save_figure", lambda fig, path: figures.append(fig))
    maps.draw("unused.png", "title", None, np.zeros((2, 3)), panels)
    return figures[0].axes[-1]


def test_maps_draw_every_mode_with_its_weight_and_k1_as_before(setup, monkeypatch):
    records = Records.load(str(setup["root"] / "tfds"))
    emb = ev.Embeddings(records, progress=False)
    take = "uniB_cook_4_1"
    rows, _ = maps.pick_map_examples(records, take, k=1)
    real = np.flatnonzero(records.meta["task_mask"][rows[0]])
    single = [int(t) for t in real if records.mode_counts()[rows[0], t] == 1][:1]
    preds = {
        k: ev.Slap.load(setup[k]).grid(emb, records, records.rows(takes=[take]))
        for k in ("slap", "slap_modes")
    }
    # K = 1 on a single-mode task: the panel and the drawing of before (one circle per
    # region, no weights).
    k1 = maps.map_panels(records, {"slap": preds["slap"]}, take, rows, single, [None])
    task = k1[0]["tasks"][0]
    assert set(task) == {"label", "truth", "pred"} and len(task["pred"]["slap"]) == 2
    before = copy.deepcopy(k1)
    ax = captured_map(monkeypatch, k1)
    assert len(ax.patches) == 1 + 2 and not ax.texts  # the camera's arrow, two circles
    assert json.dumps(before, default=str) == json.dumps(k1, default=str)
    # The mixture on a two-mode task: its three modes (weights as labels) and the truth's two.
    two = [int(t) for t in real if records.mode_counts()[rows[0], t] == 2][:1]
    panels = maps.map_panels(records, preds, take, rows, two, [None])
    task = panels[0]["tasks"][0]
    mu, sigma, modes = task["pred"]["slap_modes"]
    w = preds["slap_modes"].weights[rows[0], two[0]]
    assert [m[0] for m in modes] == pytest.approx(w[w >= 0.01].tolist())
    assert [m[0] for m in task["truth_modes"]] == [0.6, 0.4]
    ax = captured_map(monkeypatch, panels)
    labels = sorted(t.get_text() for t in ax.texts)
    assert labels == sorted(["0.60", "0.40", *(f"{m[0]:.2f}" for m in modes)])
    # The arrow; the truth's circle and its modes' two; K = 1's; the mixture's disc and ring
    # per mode.
    assert len(ax.patches) == 1 + 1 + 2 + 1 + 2 * len(modes)


def test_obstacles_come_from_the_synthetic_kitchens(tmp_path):
    from slapjax.sim import ground_truth, world

    kitchen = world.make_kitchen(0, np.random.default_rng(0))
    path = tmp_path / ground_truth.FILE
    path.write_text(json.dumps({"schema_version": 1, "kitchens": {kitchen.key: kitchen.to_json()}}))
    obstacles = mm.load_obstacles(str(path), [kitchen.key, "uniA/11"])
    assert set(obstacles) == {kitchen.key}  # kitchens without ground truth are not checked
    free, resolution = obstacles[kitchen.key]
    box = next(b for b in kitchen.boxes if b.station and b.lo[2] < 1.2)
    stand = next(iter(kitchen.stations.values())).stand
    centre = (np.asarray(box.lo) + np.asarray(box.hi)) / 2
    points = np.array([centre, [stand[0], stand[1], 1.6], [-0.5, 1.0, 1.6]])
    assert mm.in_obstacle(points, free, resolution).tolist() == [True, False, True]


def test_cli_passes_the_mixture_run(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(ev, "evaluate", lambda workdir, **kw: seen.append(kw["modes"]))
    run = tmp_path / "synthetic"
    assert ev.main(["--workdir", str(run)]) == 0  # no <workdir>_modes: no mixture run
    (tmp_path / "synthetic_modes").mkdir()
    assert ev.main(["--workdir", str(run)]) == 0
    assert ev.main(["--workdir", str(run), "--modes", "none"]) == 0
    assert ev.main(["--workdir", str(run), "--modes", "elsewhere"]) == 0
    assert seen == [None, str(tmp_path / "synthetic_modes"), None, "elsewhere"]


def test_a_mixture_run_evaluates_on_its_own(setup):
    r = ev.evaluate(setup["slap_modes"], progress=False)
    assert r["modes"]["runs"]["slap"] == {
        "run": setup["slap_modes"],
        "modes": 3,
        "label": "SLAP (K=3)",
    }
    assert np.isfinite(r["localization"]["cells"][mm.MAIN]["slap"]["mean"])
    assert r["modes"]["multi_mode"]["all"]["slap"]["pairs"] > 0
    md = open(os.path.join(setup["slap_modes"], "report.md")).read()
    assert "each predicted mode is a disc labelled with its weight" in md
