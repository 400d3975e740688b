"""A heading per task region (issue 29), export and service: head.json declares the heading,
the torch predictor and `/v1/predict` answer `heading: {mean, kappa}` per region (and per
mode) within 1e-4 of JAX, and an export without a heading is written and answers as today."""

import io
import json

import jax
import numpy as np
import pytest
from PIL import Image
from test_modes_export import post, ready_client

from slapjax import clip as clip_lib
from slapjax import config as cfg
from slapjax import model
from slapjax.export import torch_predictor as tp
from slapjax.export import writer
from slapjax.export.serving import answers
from slapjax.export.torch_predictor import ExportError
from slapjax.run import Run

TASKS = ["turn on the stove", "wash the dishes", "get a plate"]
PARITY = 1e-4  # the issue's tolerance, torch against JAX


def memory_run(*overrides) -> Run:
    """A Run of the tiny CLIP and a random head (large enough weights that the headings and
    kappas differ from pair to pair)."""
    config = cfg.load_experiment("smoke", None, ["model.head_width=32", *overrides])
    clip_config = clip_lib.preset("tiny")
    head = model.head_from_config(config)
    x = np.zeros((1, clip_config.projection_dim), np.float32)
    params = head.init(jax.random.key(0), x, x[:, None])["params"]
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda v: rng.normal(0, 0.3, v.shape).astype(np.float32), params)
    clip_params = clip_lib.init_params(clip_config, jax.random.key(1))
    return Run(config, clip_config, {"clip": clip_params, "head": params})


@pytest.fixture(scope="module", params=[1, 3], ids=["k1", "k3"])
def exported(request, tmp_path_factory):
    run = memory_run("model.heading=true", f"model.modes={request.param}")
    out = tmp_path_factory.mktemp("heading") / "export"
    summary = writer.write_export(run, out)  # checked against JAX on the way (1e-4)
    return dict(run=run, export=out, summary=summary, modes=request.param)


def test_head_json_declares_the_heading(exported):
    spec = json.loads((exported["export"] / tp.HEAD_JSON).read_text())
    k = exported["modes"]
    assert spec["heading"]["layout"] == tp.HEADING_LAYOUT
    assert spec["heading"]["eps"] == model.HEADING_EPS
    assert spec["layers"][-1] == dict(
        name="heading", type="linear", in_features=32, out_features=3 * k, bias=True
    )
    predictor = tp.SlapPredictor.from_export(exported["export"])
    assert predictor.heading and predictor.modes == k
    assert {"heading_mean", "heading_kappa"} <= set(exported["summary"]["max_abs_diff"])
    assert "predict_heading" in (exported["export"] / tp.README).read_text()


def test_the_torch_heading_matches_jax_within_1e4(exported):
    run = exported["run"]
    predictor = tp.SlapPredictor.from_export(exported["export"])
    size = run.image_size
    images = np.random.default_rng(7).integers(0, 256, (4, size, size, 3), dtype=np.uint8)
    want_mean, want_kappa = run.predict_heading(images, TASKS)
    mean, kappa = (t.numpy() for t in predictor.predict_heading(images, TASKS))
    assert mean.shape == want_mean.shape and kappa.shape == want_kappa.shape
    assert np.std(want_mean) > 0.05 and np.std(want_kappa) > 1e-3  # not all alike
    turn = np.angle(np.exp(1j * (mean.astype(np.float64) - want_mean)))
    assert np.abs(turn).max() <= PARITY
    assert np.all(np.abs(kappa - want_kappa) <= PARITY * np.maximum(want_kappa, 1.0))
    # The regions are what they are without the heading (predict, and predict_each's rows).
    rows = predictor.predict_each(images[:2], [TASKS, TASKS[:1]], with_heading=True)
    plain = predictor.predict_each(images[:2], [TASKS, TASKS[:1]])
    for i, (got, before) in enumerate(zip(rows, plain, strict=True)):
        assert len(got) == len(before) + 1
        for a, b in zip(got, before, strict=False):
            np.testing.assert_array_equal(a.numpy(), b.numpy())
        np.testing.assert_allclose(got[-1][..., 0].numpy(), mean[i, : len(got[-1])], atol=1e-5)


def test_the_service_answers_the_heading(exported):
    run = exported["run"]
    predictor = tp.SlapPredictor.from_export(exported["export"])
    array = np.random.default_rng(14).integers(0, 256, (40, 40, 3), dtype=np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    client = ready_client(exported["export"])
    try:
        health = client.get("/healthz").json()
        assert health["status"] == "ready" and health["heading"] is True
        reply = post(client, buffer.getvalue(), TASKS)
        assert reply.status_code == 200, reply.text
        regions = reply.json()["regions"]
        mean, kappa = (t[0].numpy() for t in predictor.predict_heading(array, TASKS))
        for t, region in enumerate(regions):
            assert set(region["heading"]) == {"mean", "kappa"}
            if exported["modes"] == 1:
                assert region["heading"]["mean"] == pytest.approx(float(mean[t]), abs=1e-5)
                assert region["heading"]["kappa"] == pytest.approx(float(kappa[t]), rel=1e-5)
            else:
                for m in region["modes"]:
                    assert set(m["heading"]) == {"mean", "kappa"}
                got = sorted(m["heading"]["mean"] for m in region["modes"])
                np.testing.assert_allclose(got, np.sort(mean[t]), atol=1e-5)
                assert region["heading"] == region["modes"][0]["heading"]  # the heaviest's
        reply = post(client, buffer.getvalue(), TASKS[:2], "/v1/task-obstacle", sigma_bound=2.0)
        assert reply.status_code == 200, reply.text
        assert all("heading" in r for r in reply.json()["regions"])
    finally:
        client.__exit__(None, None, None)
    assert run.heading


def test_an_export_without_a_heading_is_todays(tmp_path):
    run = memory_run()
    spec = writer.head_spec(run.config, run.clip_config, {"step": 1})
    assert "heading" not in spec and all(layer["name"] != "heading" for layer in spec["layers"])
    old = run.config.copy_and_resolve_references()
    with old.unlocked():  # a run folder from before headings
        del old.model["heading"], old.model["heading_weight"]
    assert writer.head_spec(old, run.clip_config, {"step": 1}) == spec
    summary = writer.write_export(run, tmp_path / "export")
    assert set(summary["max_abs_diff"]) == {"e_v", "e_l", "mean", "sigma"}
    predictor = tp.SlapPredictor.from_export(tmp_path / "export")
    assert not predictor.heading
    with pytest.raises(ValueError, match="no heading"):
        predictor.predict_heading(np.zeros((1, 32, 32, 3), np.uint8), TASKS)
    out = predictor.predict_each(np.zeros((1, 32, 32, 3), np.uint8), [TASKS])[0]
    assert len(out) == 2
    regions = answers.regions(TASKS, tuple(t.numpy() for t in out))
    assert all(set(r) == {"task", "mean", "sigma"} for r in regions)


def test_a_heading_run_refuses_an_onnx_export(tmp_path):
    run = memory_run("model.heading=true")
    with pytest.raises(ExportError, match="ONNX graphs carry no heading"):
        writer.write_export(run, tmp_path / "export", format="onnx")
    assert not (tmp_path / "export").exists()


def test_the_predict_command_says_which_way_to_face(exported, tmp_path, capsys):
    """`python -m slapjax predict` with a heading export: every line (every mode's) ends with
    the way to face, the JSON carries the service's heading per region and mode, and the plot
    is written."""
    from slapjax.export import predict_cli

    array = np.random.default_rng(21).integers(0, 256, (48, 40, 3), dtype=np.uint8)
    Image.fromarray(array).save(tmp_path / "photo.png")
    flags = ["--export", str(exported["export"]), "--image", str(tmp_path / "photo.png")]
    flags += ["--out", str(tmp_path / "plot.png"), "--json", str(tmp_path / "answer.json")]
    assert predict_cli.main([*flags, "--task", TASKS[0], "--task", TASKS[1]]) == 0
    lines = capsys.readouterr().out.splitlines()
    k = exported["modes"]
    said = [line for line in lines if line.startswith("      mode" if k > 1 else "  '")]
    assert len(said) == 2 * k and all("deg" in line.split("; face ")[1] for line in said)
    regions = json.loads((tmp_path / "answer.json").read_text())["regions"]
    predictor = tp.SlapPredictor.from_export(exported["export"])
    mean, kappa = (t[0].numpy() for t in predictor.predict_heading(array, TASKS[:2]))
    for t, region in enumerate(regions):
        if k == 1:
            assert region["heading"]["mean"] == pytest.approx(float(mean[t]), abs=1e-5)
            assert region["heading"]["kappa"] == pytest.approx(float(kappa[t]), rel=1e-5)
            assert f"face {abs(np.degrees(mean[t])):.0f} deg" in said[t]
        else:
            got = sorted(m["heading"]["mean"] for m in region["modes"])
            np.testing.assert_allclose(got, np.sort(mean[t]), atol=1e-5)
    assert (tmp_path / "plot.png").stat().st_size > 10_000
