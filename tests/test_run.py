"""`slapjax.run.Run`: loading a run folder (latest or a given step), predicting, pairing, and
one text tower that traces once per batch shape however many calls meet new strings."""

import numpy as np
import pytest
from run_fixture import tiny, write_run

from slapjax import model, predictor
from slapjax.run import Run, RunError


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    config, clip_config, first = tiny(0)
    _, _, second = tiny(1)
    workdir = write_run(
        tmp_path_factory.mktemp("run") / "r", config, clip_config, {3: first, 7: second}
    )
    return {"workdir": workdir, "params": {3: first, 7: second}}


def test_from_workdir_restores_the_latest_or_a_given_step(folder):
    latest = Run.from_workdir(folder["workdir"])
    assert latest.step == 7 and latest.workdir == folder["workdir"]
    early = Run.from_workdir(folder["workdir"], step=3)
    assert early.step == 3
    for run, step in ((latest, 7), (early, 3)):
        want = folder["params"][step]["head"]["out"]["kernel"]
        np.testing.assert_array_equal(run.params["head"]["out"]["kernel"], want)
    assert predictor.SlapModel is Run


def test_a_folder_that_is_not_a_run_is_named(tmp_path):
    with pytest.raises(RunError, match="is not a training run .no config.json"):
        Run.from_workdir(str(tmp_path / "nope"))


def test_pairs_agree_with_predict(folder):
    run = Run.from_workdir(folder["workdir"])
    images = np.random.default_rng(0).integers(0, 256, (2, 32, 32, 3), dtype=np.uint8)
    texts = ["turn on the stove", "wash the dishes", "open the fridge"]
    mu, sigma = run.predict(images, texts)
    assert mu.shape == (2, 3, 3) and sigma.shape == (2, 3)
    e_v = np.asarray(model.image_embeddings(run.params["clip"], run.clip_config, images))
    e_l = run.text_embeddings(texts)
    b, t = np.meshgrid(np.arange(2), np.arange(3), indexing="ij")
    mu_p, sigma_p = run.pairs(e_v[b.ravel()], e_l[t.ravel()])
    np.testing.assert_allclose(mu_p.reshape(2, 3, 3), mu, atol=1e-5)
    np.testing.assert_allclose(sigma_p.reshape(2, 3), sigma, atol=1e-5)


def test_new_strings_in_many_calls_trace_the_text_tower_once(monkeypatch):
    # A CLIP config no other test uses, so its text tower has not been traced yet.
    config, clip_config, params = tiny(2, logit_scale_init_value=1.2345)
    run = Run(config, clip_config, params)
    traces = []
    real = model.text_embeddings

    def counted(p, c, ids):
        traces.append(ids.shape)  # runs while jax traces, not when the compiled tower runs
        return real(p, c, ids)

    monkeypatch.setattr(model, "text_embeddings", counted)
    strings = [f"task number {i}" for i in range(100)]
    chunks = [run.text_embeddings(strings[i : i + 10]) for i in range(0, 100, 10)]
    assert len(traces) == 1, f"the text tower traced {len(traces)} times: {traces}"
    # Cached strings come back without a call, in the order asked.
    again = run.text_embeddings([strings[42], strings[3]])
    np.testing.assert_array_equal(again, np.stack([chunks[4][2], chunks[0][3]]))
    assert len(traces) == 1
