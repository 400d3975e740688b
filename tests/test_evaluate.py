"""Evaluation metrics on cases with known answers, and `evaluate()` end to end on tiny runs."""

import json
import os

import jax
import numpy as np
import pytest
from run_fixture import write_run
from scipy import stats

from slapjax import clip as clip_lib
from slapjax import config as cfg
from slapjax import evaluate as ev
from slapjax import geometry, model, regions

# ----------------------------------------------------------------------------
# Pure metrics
# ----------------------------------------------------------------------------


def test_frechet_matches_the_formula_and_the_training_loss():
    mu1, mu2 = np.array([1.0, 2.0, 0.5]), np.array([0.0, 0.0, 0.5])
    assert ev.frechet(mu1, 0.3, mu2, 0.1) == pytest.approx(np.sqrt(1 + 4 + 2 * 0.2**2))
    assert ev.viewer_distance(np.array([3.0, 4.0, 0.0]), 0.5) == pytest.approx(np.sqrt(25 + 0.5))
    # The numpy form evaluation reports is the JAX form training differentiates.
    rng = np.random.default_rng(0)
    mu, sigma = rng.normal(size=(2, 5, 3)), rng.uniform(0.0, 1.0, (2, 5))
    np.testing.assert_allclose(
        regions.frechet_distance_np(mu[0], sigma[0], mu[1], sigma[1]),
        np.asarray(regions.frechet_distance(mu[0], sigma[0], mu[1], sigma[1])),
        rtol=1e-6,
    )


def truth_case():
    """4 images x 3 task slots of one take; the active task's region sits at the viewer."""
    n, t = 4, 3
    rng = np.random.default_rng(0)
    target_mean = rng.uniform(1.0, 3.0, (n, t, 3))  # other tasks >= 1 m away
    target_sigma = rng.uniform(0.05, 0.3, (n, t))
    active = np.array([0, 1, 2, 1])
    target_mean[np.arange(n), active] = 0.05  # the task being done here
    target_sigma[np.arange(n), active] = 0.05
    task_mask = np.ones((n, t), bool)
    return target_mean, target_sigma, active, task_mask


def test_a_predictor_returning_the_truth_scores_zero_and_full_grounding():
    mean, sigma, active, mask = truth_case()
    d = ev.frechet(mean, sigma, mean, sigma)
    np.testing.assert_array_equal(d, 0.0)
    rows, cand, answer = ev.draw_candidates(active, mask, np.arange(4), seed=0)
    assert len(rows) == 4 and cand.shape == (4, 3)
    # Every draw holds the active slot and two distinct others.
    for r, c, a in zip(rows, cand, answer, strict=True):
        assert c[a] == active[r] and len(set(c.tolist())) == 3
    score = -ev.viewer_distance(mean, sigma)
    correct = ev.choose(score[rows[:, None], cand], lowest=False) == answer
    assert correct.all()
    res = ev.accuracy_summary(correct, 1 / 3)
    assert res["accuracy"] == 1.0 and res["n"] == 4
    assert res["p_vs_chance"] == pytest.approx((1 / 3) ** 4)


def test_grounding_accuracy_of_a_known_wrong_answer():
    mean, sigma, active, mask = truth_case()
    rows, cand, answer = ev.draw_candidates(active, mask, np.arange(4), seed=1)
    # Negated score picks the farthest task: never right.
    score = ev.viewer_distance(mean, sigma)
    correct = ev.choose(score[rows[:, None], cand], lowest=False) == answer
    assert not correct.any()


def test_draws_skip_images_without_an_active_task_or_enough_tasks():
    active = np.array([-1, 0, 0])
    mask = np.array([[1, 1, 1], [1, 1, 0], [1, 1, 1]], bool)
    rows, cand, _ = ev.draw_candidates(active, mask, np.arange(3), seed=0)
    assert rows.tolist() == [2]
    # Draws depend only on (seed, record): evaluating one row gives the same set.
    rows1, cand1, _ = ev.draw_candidates(active, mask, np.array([2]), seed=0)
    np.testing.assert_array_equal(cand1, cand)


def test_cells_split_pairs_by_image_block_and_task_split():
    heldout = np.array([True, False])
    seen = np.array([[True, False], [True, False]])
    mask = np.array([[True, True], [True, True]])
    cells = ev.cell_masks(heldout, seen, mask)
    assert cells["unseen_image_unseen_task"].tolist() == [[False, True], [False, False]]
    assert cells["seen_image_unseen_task"].tolist() == [[False, False], [False, True]]
    assert cells["unseen_image_seen_task"].tolist() == [[True, False], [False, False]]
    only_second = ev.cell_masks(heldout, seen, mask, rows=np.array([False, True]))
    assert not only_second["unseen_image_unseen_task"].any()


def test_group_summaries_and_per_task_means_by_hand():
    values = np.array([[1.0, 2.0], [3.0, 5.0]])
    mask = np.array([[True, True], [True, False]])
    groups = np.array(["a", "b"])
    out = ev.group_summaries(values, mask, groups)
    assert out["a"]["mean"] == 1.5 and out["a"]["std"] == 0.5 and out["a"]["n"] == 2
    assert out["b"]["mean"] == 3.0 and out["b"]["n"] == 1
    tasks, means = ev.per_task_means(values, mask, np.array([[7, 9], [9, 7]]))
    assert tasks.tolist() == [7, 9] and means.tolist() == [1.0, 2.5]


def test_paired_test_matches_scipy():
    a = np.array([0.9, 0.7, 1.3, 0.8, 1.1, 0.6])
    b = np.array([0.5, 0.6, 0.7, 0.5, 0.9, 0.6])
    res = ev.paired_test(a, b)
    ref = stats.ttest_rel(a, b)
    assert res["t"] == pytest.approx(ref.statistic) and res["p"] == pytest.approx(ref.pvalue)
    assert res["dof"] == 5 and res["n"] == 6
    # By hand: t = mean(diff) / (std(diff, ddof=1) / sqrt(n)).
    diff = a - b
    assert res["t"] == pytest.approx(diff.mean() / (diff.std(ddof=1) / np.sqrt(6)))
    with pytest.raises(ValueError, match="equal shapes"):
        ev.paired_test(a, b[:3])


def test_phrase_spread_by_hand():
    # Two phrasings 2 m apart along x: RMS distance to their mean is 1 m.
    pos = np.array([[[0.0, 0.0, 1.0], [2.0, 0.0, 5.0], [9.0, 9.0, 9.0]]])
    valid = np.array([[True, True, False]])
    assert ev.phrase_spread(pos, valid)[0] == pytest.approx(1.0)
    # Identical predictions: no spread; a single phrasing: undefined.
    assert ev.phrase_spread(np.zeros((1, 3, 3)), np.ones((1, 3), bool))[0] == 0.0
    assert np.isnan(ev.phrase_spread(pos, np.array([[True, False, False]]))[0])


def test_finetune_table_assembles_from_given_numbers():
    def s(mean, std):
        return {"mean": mean, "std": std, "median": mean, "n": 10}

    results = {
        "synth_k10_0": {
            "kitchen": "synth/1011",
            "demo_unseen": {
                "clip_nn": s(0.28, 0.3),
                "base": s(0.55, 0.3),
                "head": s(0.2, 0.2),
                "all": s(0.18, 0.2),
            },
        },
        "synth_k11_0": {
            "kitchen": "synth/1012",
            "demo_unseen": {"clip_nn": s(0.34, 0.5), "base": s(0.7, 0.3), "head": s(0.31, 0.4)},
        },
    }
    table = ev.finetune_table(results, "demo_unseen").splitlines()
    pooled = {"kitchen": "all demos", "demo_unseen": {"base": s(0.6, 0.3), "head": s(0.25, 0.3)}}
    with_pooled = ev.finetune_table({**results, ev.POOLED: pooled}, "demo_unseen").splitlines()
    assert with_pooled[0].endswith("| all demos d_F ↓ |")
    assert with_pooled[3] == "| SLAP (base) | 0.55 ± 0.30 | 0.70 ± 0.30 | 0.60 ± 0.30 |"
    assert with_pooled[2] == "| CLIP-NN | 0.28 ± 0.30 | 0.34 ± 0.50 | — |"
    assert table[0] == "|  | synth/1011 (synth_k10_0) d_F ↓ | synth/1012 (synth_k11_0) d_F ↓ |"
    assert table[2] == "| CLIP-NN | 0.28 ± 0.30 | 0.34 ± 0.50 |"
    assert table[3] == "| SLAP (base) | 0.55 ± 0.30 | 0.70 ± 0.30 |"
    assert table[4] == "| SLAP (FT A) | 0.20 ± 0.20 | **0.31 ± 0.40** |"
    assert table[5] == "| SLAP (FT all) | **0.18 ± 0.20** | — |"


def test_summary_ignores_nan_and_handles_empty():
    assert ev.summary([1.0, np.nan, 3.0]) == {"mean": 2.0, "std": 1.0, "median": 2.0, "n": 2}
    assert ev.summary([])["n"] == 0 and ev.fmt_stat(ev.summary([])) == "—"


# ----------------------------------------------------------------------------
# evaluate() end to end on tiny runs
# ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def runs(tmp_path_factory, tfds_dir):
    """The session's tiny dataset, a 'pretrained' tiny CLIP, SLAP + E_V-frozen runs and two
    fine-tunings, written without training (run_fixture.write_run: evaluation needs
    parameters, not training; tests/test_train.py covers the trainer)."""
    root = tmp_path_factory.mktemp("eval")
    clip_config = clip_lib.preset("tiny")
    pretrained = clip_lib.init_params(clip_config, jax.random.key(3))
    clip_lib.save_hf(clip_config, pretrained, root / "clip")
    common = [f"data.dir={tfds_dir}", f"clip.init={root / 'clip'}"]
    config = cfg.load_experiment("smoke", None, [*common, "data.exclude_kitchens=uniB/7"])
    head = model.head_from_config(config)
    x = np.zeros((1, clip_config.projection_dim), np.float32)

    def params(seed, vision_shift=0.0):
        clip = jax.tree.map(np.asarray, pretrained)
        if vision_shift:
            # A "fine-tuned" E_V: different weights, so a different embedding cache.
            clip = dict(
                clip,
                visual_projection=jax.tree.map(
                    lambda a: a + vision_shift, clip["visual_projection"]
                ),
            )
        h = head.init(jax.random.key(seed), x, x[:, None])["params"]
        return {"clip": clip, "head": jax.tree.map(np.asarray, h)}

    runs_dir = root / "runs"
    base = write_run(runs_dir / "slap", config, clip_config, {0: params(0, 0.01)})
    frozen_config = cfg.load_experiment(
        "smoke", None, [*common, "data.exclude_kitchens=uniB/7", "model.train_vision=false"]
    )
    frozen = write_run(runs_dir / "slap_ev_frozen", frozen_config, clip_config, {0: params(1)})
    ft = runs_dir / "slap_ft"
    for seed, (name, exp) in enumerate((("head", "finetune_head"), ("all", "finetune_all"))):
        ft_config = cfg.load_experiment(
            exp, f"parent=smoke,from={base},take=uniB_cook_4_1,epochs=1", common
        )
        write_run(
            ft / "uniB_cook_4_1" / name,
            ft_config,
            clip_config,
            {0: params(2 + seed, 0.01 * (1 + seed))},
        )
    return {"root": root, "tfds": tfds_dir, "base": base, "frozen": frozen, "ft": str(ft)}


@pytest.fixture(scope="module")
def report(runs):
    return ev.evaluate(runs["base"], frozen=runs["frozen"], finetune=runs["ft"], progress=False)


def test_evaluate_writes_every_section_and_plot(runs, report):
    base = runs["base"]
    on_disk = json.load(open(os.path.join(base, "report.json")))
    assert on_disk["test_kitchens"] == ["uniA/11"] == report["test_kitchens"]
    g = on_disk["grounding"]
    assert g["chance"] == pytest.approx(1 / 3)
    assert set(g["methods"]) == {"slap", "slap_ev_frozen", "clip_nn", "truth"}
    loc = on_disk["localization"]
    cell = loc["cells"]["unseen_image_unseen_task"]
    assert cell["slap"]["n"] == cell["clip_nn"]["n"] > 0
    assert set(loc["per_kitchen"]) == {"uniA/11"}
    assert "clip_nn_vs_slap" in loc["tests"]
    assert on_disk["rephrasing"]["pairs"] == cell["slap"]["n"]
    assert np.isfinite(on_disk["rephrasing"]["methods"]["slap"]["mean"])
    ft = on_disk["finetune"]["uniB_cook_4_1"]
    assert ft["kitchen"] == "uniB/7" and ft["held_out_of_base"]
    assert set(ft["demo_unseen"]) == {"clip_nn", "base", "head", "all"}
    md = open(os.path.join(base, "report.md")).read()
    for heading in (
        "Affordance grounding",
        "Table I",
        "Rephrasing",
        "Table III",
        "Navigation",
        "Maps",
    ):
        assert heading in md
    for f in ["grounding.png", "localization.png", "finetune.png"] + [
        m["file"] for m in on_disk["plots"]["maps"]
    ]:
        assert os.path.getsize(os.path.join(base, f)) > 1000, f


def test_slap_predictions_equal_the_run_applied_by_hand(runs):
    slap = ev.Slap.load(runs["base"])
    run = slap.run
    records = ev.Records.load(run.config.data.dir)
    emb = ev.Embeddings(records, progress=False)
    rows = records.rows(kitchens=["uniA/11"])
    pred = slap.grid(emb, records, rows)
    r = int(np.flatnonzero(rows)[0])
    from slapjax import input_pipeline

    image = np.asarray(input_pipeline.data_source(records.data_dir)[r]["image"])[None]
    slots = np.flatnonzero(records.meta["task_mask"][r])
    texts = [records.tasks[records.meta["task_index"][r, t]]["description"] for t in slots]
    e_l = emb.texts(run.params["clip"], run.clip_config, texts)[None]
    mu, sigma = model.predict(run.params, run.clip_config, run.head, image, e_l)
    np.testing.assert_allclose(pred.mu[r, slots], np.asarray(mu)[0], atol=1e-5)
    np.testing.assert_allclose(pred.sigma[r, slots], np.asarray(sigma)[0], atol=1e-5)
    # CLIP-NN: the viewer at its best frame, seen from record r.
    nn = ev.ClipNN(run.config.clip.init)
    p = nn.grid(emb, records, rows)
    g = records.meta["task_index"][r, slots[0]]
    best = nn.best_rows[g]
    assert records.meta["take_index"][best] == records.meta["take_index"][r]
    want = geometry.world_to_ego(
        records.meta["position"][best], records.meta["position"][r], records.meta["yaw"][r]
    )
    np.testing.assert_allclose(p.mu[r, slots[0]], want, atol=1e-5)


def test_cli_names_a_missing_run(tmp_path, capsys):
    assert ev.main(["--workdir", str(tmp_path / "nope")]) == 2
    assert "no config.json" in capsys.readouterr().err


def test_demo_helpers_on_the_report(runs, report):
    from experiments.orchestrate import demo

    text = demo.headline(report)
    assert "CLIP-NN" in text and "grounding (chance 33%)" in text and "uniB/7" in text
    tfds_dir = str(runs["tfds"])
    assert demo.demo_takes(tfds_dir, ["uniB/7", "uniA/11"], 1) == ["uniB_cook_4_1", "uniA_cook_1_2"]
    assert demo.demo_takes(tfds_dir, ["uniA/11"]) == ["uniA_cook_1_2", "uniA_cook_1_3"]
    with pytest.raises(ValueError, match="'uniC/1' has no takes"):
        demo.demo_takes(tfds_dir, ["uniC/1"])
