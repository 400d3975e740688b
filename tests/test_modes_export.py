"""Mixture exports (model.modes = K > 1): head.json declares the modes, the torch predictor
returns every mode within 1e-4 of JAX (`Run.predict_modes`), and the predict command and the
service answer them; K = 1 exports keep today's head.json, shapes and answers."""

import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file
from starlette.testclient import TestClient

from slapjax import obstacles
from slapjax.export import predict_cli, writer
from slapjax.export import torch_predictor as tp
from slapjax.export.serving import answers
from slapjax.export.serving.app import Options, create_app
from slapjax.run import Run

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
K = 3
TASKS = ["turn on the stove", "Wash   the DISHES!!", "get a plate", "café’s knife &amp; fork"]
PARITY = 1e-4  # the issue's tolerance, torch against JAX


# =============================================================================
# Fixtures: a one-step K = 3 smoke run and its export; a K = 1 run's export from memory
# =============================================================================


@pytest.fixture(scope="module")
def mixture(k3_run):
    """The session's one-step K = 3 smoke run and its export (tests/conftest.py), as the
    existing export tests: exported by the command, which verifies the folder against JAX."""
    run = Run.from_workdir(str(k3_run["workdir"]))
    assert run.config.model.modes == K
    return dict(k3_run, run=run)


@pytest.fixture(scope="module")
def predictor(mixture):
    return tp.SlapPredictor.from_export(mixture["export"])


def images(run, n, seed):
    size = run.image_size
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def unimodal(mixture, tmp_path_factory):
    """A K = 1 Run of the same config with the K = 3 run's CLIP, exported from memory."""
    run = mixture["run"]
    config = run.config.copy_and_resolve_references()
    config.model.modes = 1
    rng = np.random.default_rng(0)
    head = {
        name: {k: rng.normal(0, 0.2, v.shape).astype(np.float32) for k, v in layer.items()}
        for name, layer in run.params["head"].items()
    }
    head["out"] = {
        "kernel": head["out"]["kernel"][:, :4].copy(),
        "bias": head["out"]["bias"][:4].copy(),
    }
    single = Run(config, run.clip_config, {"clip": run.params["clip"], "head": head})
    out = tmp_path_factory.mktemp("unimodal") / "export_k1"
    summary = writer.write_export(single, out)
    return dict(run=single, export=out, summary=summary)


# =============================================================================
# head.json
# =============================================================================


def test_head_json_declares_the_modes(mixture):
    export, run = mixture["export"], mixture["run"]
    spec = json.loads((export / tp.HEAD_JSON).read_text())
    width = int(run.config.model.head_width)
    assert spec["modes"] == K and spec["mode_layout"] == tp.MODE_LAYOUT
    assert spec["layers"][-1] == dict(
        name="out", type="linear", in_features=width, out_features=5 * K, bias=True
    )
    assert f"o = out(h).reshape(..., {K}, 5)" in spec["forward"]
    assert set(spec["output"]) == {"weight", "mean", "sigma", "single_region"}
    tensors = load_file(str(export / tp.HEAD_WEIGHTS))
    assert tensors["out.weight"].shape == (5 * K, width) and tensors["out.bias"].shape == (5 * K,)
    # The layout: out row 5k + j is mode k's field j (0 logit, 1-3 mean, 4 raw sigma).
    kernel = np.asarray(run.params["head"]["out"]["kernel"])
    np.testing.assert_array_equal(tensors["out.weight"], kernel.T)
    assert f'"modes": {K}' in (export / tp.README).read_text()
    assert run.modes == K and tp.SlapPredictor.from_export(export).modes == K


def test_a_one_mode_head_json_is_todays(mixture, unimodal):
    """K = 1: no "modes" field, 4 outputs, the same spec as a config from before modes."""
    config = unimodal["run"].config
    spec = writer.head_spec(config, unimodal["run"].clip_config, {"step": 1})
    assert "modes" not in spec and "mode_layout" not in spec
    assert spec["layers"][-1]["out_features"] == 4
    assert spec["forward"][-2:] == ["mean = o[..., 0:3]", "sigma = softplus(o[..., 3]) + sigma_min"]
    old = config.copy_and_resolve_references()
    del old.model["modes"]  # a run folder written before model.modes existed
    assert writer.head_spec(old, unimodal["run"].clip_config, {"step": 1}) == spec
    written = json.loads((unimodal["export"] / tp.HEAD_JSON).read_text())
    assert "modes" not in written and written["layers"] == spec["layers"]
    assert "mixture" not in (unimodal["export"] / tp.README).read_text()
    assert set(unimodal["summary"]["max_abs_diff"]) == {"e_v", "e_l", "mean", "sigma"}


def edited(folder, tmp_path, change, name="edited"):
    copy = tmp_path / name
    shutil.copytree(folder, copy)
    spec = json.loads((copy / tp.HEAD_JSON).read_text())
    change(spec)
    (copy / tp.HEAD_JSON).write_text(json.dumps(spec))
    writer.write_manifest(copy)  # the manifest agrees, so the head's own check must catch it
    return copy


def test_bad_mode_fields_are_refused_naming_head_json(mixture, unimodal, tmp_path):
    def expect(folder, pattern):
        with pytest.raises(tp.ExportError, match=pattern):
            tp.SlapPredictor.from_export(folder)

    export = mixture["export"]
    for i, (value, pattern) in enumerate(
        [
            (0, r"head\.json: field 'modes' must be >= 1, got 0"),
            (True, r"head\.json: field 'modes' has a bad value True"),
            ("3", r"head\.json: field 'modes' has a bad value '3'"),
            # Weights for 3 modes read as 2: the out layer's shape says so.
            (2, r"head\.safetensors: out\.(weight|bias) has shape \(15.*implies \(10"),
        ]
    ):
        expect(edited(export, tmp_path, lambda s, v=value: s.update(modes=v), f"m{i}"), pattern)
    expect(
        edited(export, tmp_path, lambda s: s.update(mode_layout="mean first"), "layout"),
        r"head\.json: mode_layout 'mean first', this predictor reads",
    )
    expect(
        edited(export, tmp_path, lambda s: s.pop("mode_layout"), "no_layout"),
        r"head\.json: missing field 'mode_layout'",
    )
    # An explicit "modes": 1 is K = 1 (no layout needed); no field at all is K = 1 too.
    explicit = edited(unimodal["export"], tmp_path, lambda s: s.update(modes=1), "k1")
    assert tp.SlapPredictor.from_export(explicit).modes == 1
    assert tp.SlapPredictor.from_export(unimodal["export"]).modes == 1


# =============================================================================
# The predictor against JAX
# =============================================================================


def test_every_mode_matches_jax_within_1e4(mixture, predictor):
    run = mixture["run"]
    batch = images(run, 3, seed=7)
    ref_w, ref_mu, ref_sigma = run.predict_modes(batch, TASKS)
    weight, mean, sigma = (t.numpy() for t in predictor.predict_modes(batch, TASKS))
    assert weight.shape == (3, len(TASKS), K) and mean.shape == (3, len(TASKS), K, 3)
    assert sigma.shape == (3, len(TASKS), K)
    np.testing.assert_allclose(weight, ref_w, atol=PARITY)
    np.testing.assert_allclose(mean, ref_mu, atol=PARITY)
    np.testing.assert_allclose(sigma, ref_sigma, atol=PARITY)
    np.testing.assert_allclose(weight.sum(-1), 1.0, atol=1e-6)
    # The modes differ (a test that could not tell them apart would prove nothing).
    assert np.abs(mean[..., 0, :] - mean[..., 1, :]).max() > 1e-3
    # predict: the moment-matched region, as Run.predict answers it.
    ref_mean, ref_spread = run.predict(batch, TASKS)
    got_mean, got_spread = predictor.predict(batch, TASKS)
    assert got_mean.shape == (3, len(TASKS), 3) and got_spread.shape == (3, len(TASKS))
    np.testing.assert_allclose(got_mean.numpy(), ref_mean, atol=PARITY)
    np.testing.assert_allclose(got_spread.numpy(), ref_spread, atol=PARITY)


def test_fused_views_of_a_mixture_match_jax_within_1e4(mixture, predictor):
    """predict_fused: every view's modes merged (N K of them) in the poses' frame, alike."""
    from slapjax import fusion

    run = mixture["run"]
    batch = images(run, 2, seed=8)
    T = np.eye(4)
    T[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # upright camera looking along +x
    T[:3, 3] = [1.0, 2.0, 1.6]
    poses = fusion.turn_poses(T, 2)
    ref = run.predict_fused(batch, poses, TASKS)
    got = [t.numpy() for t in predictor.predict_fused(batch, poses, TASKS)]
    assert ref[1].shape == (len(TASKS), 2 * K, 3) and got[1].shape == ref[1].shape
    for a, b in zip(got, ref, strict=True):
        np.testing.assert_allclose(a, b, atol=PARITY)
    np.testing.assert_allclose(ref[0].sum(-1), 1.0, atol=1e-6)
    # The second view's modes are its own answer turned half a turn about the camera.
    w, mu, sigma = run.predict_modes(batch, TASKS)
    np.testing.assert_allclose(ref[0][:, K:], w[1] / 2, atol=1e-6)
    back = 2 * T[:3, 3] - ref[1][:, K:]  # half a turn about the vertical through the camera
    np.testing.assert_allclose(back[..., :2], T[:2, 3] + mu[1][..., :2], atol=1e-5)


def test_predict_mixture_lists_the_modes_heaviest_first(mixture, predictor):
    batch = images(mixture["run"], 2, seed=8)
    weight, mean, sigma = (t.numpy() for t in predictor.predict_modes(batch, TASKS))
    mixtures = predictor.predict_mixture(batch, TASKS)
    assert len(mixtures) == 2 and all(len(row) == len(TASKS) for row in mixtures)
    for b, row in enumerate(mixtures):
        for t, modes in enumerate(row):
            assert len(modes) == K
            weights = [w for w, _, _ in modes]
            assert weights == sorted(weights, reverse=True)
            order = np.argsort(-weight[b, t], kind="stable")
            for (w, m, s), k in zip(modes, order, strict=True):
                assert isinstance(w, float) and isinstance(s, float) and m.shape == (3,)
                assert (w, s) == (float(weight[b, t, k]), float(sigma[b, t, k]))
                np.testing.assert_array_equal(m, mean[b, t, k])


def test_predict_each_gives_predict_modes_rows(predictor, mixture):
    batch = images(mixture["run"], 2, seed=9)
    lists = [TASKS[:1], TASKS]
    out = predictor.predict_each(batch, lists)
    for b, row in enumerate(lists):
        ref = predictor.predict_modes(batch[b], row)
        assert len(out[b]) == 3
        for got, want in zip(out[b], ref, strict=True):
            assert got.shape == want[0].shape
            np.testing.assert_allclose(got.numpy(), want[0].numpy(), atol=1e-5)


def test_a_non_finite_mode_is_refused_naming_the_pair(predictor, mixture, monkeypatch):
    real = predictor.head.forward

    def one_bad_mode(e_v, e_l):
        weight, mean, sigma = real(e_v, e_l)
        sigma = sigma.clone()
        sigma[1, 0, 2] = float("nan")
        return weight, mean, sigma

    monkeypatch.setattr(predictor.head, "forward", one_bad_mode)
    with pytest.raises(tp.NonFiniteError, match=r"^image 1, task 'a': .*mode 2: .*sigma nan\)"):
        predictor.predict_mixture(images(mixture["run"], 2, seed=1), ["a", "b"])


def test_one_mode_exports_keep_their_shapes(unimodal):
    """K = 1: predict is the head's region itself; predict_modes adds a length-1 axis."""
    predictor = tp.SlapPredictor.from_export(unimodal["export"])
    run = unimodal["run"]
    batch = images(run, 2, seed=3)
    mean, sigma = predictor.predict(batch, TASKS)
    assert mean.shape == (2, len(TASKS), 3) and sigma.shape == (2, len(TASKS))
    ref_mean, ref_sigma = run.predict(batch, TASKS)
    np.testing.assert_allclose(mean.numpy(), ref_mean, atol=PARITY)
    np.testing.assert_allclose(sigma.numpy(), ref_sigma, atol=PARITY)
    weight, mode_mean, mode_sigma = predictor.predict_modes(batch, TASKS)
    assert torch.equal(weight, torch.ones(2, len(TASKS), 1))
    assert torch.equal(mode_mean[..., 0, :], mean) and torch.equal(mode_sigma[..., 0], sigma)
    ((w, m, s),) = predictor.predict_mixture(batch, TASKS)[1][2]
    assert w == 1.0 and s == float(sigma[1, 2]) and np.array_equal(m, mean[1, 2].numpy())
    pairs = predictor.predict_each(batch, [TASKS[:2], TASKS])
    assert [len(p) for p in pairs] == [2, 2] and pairs[0][0].shape == (2, 3)


# =============================================================================
# The predict command and the service
# =============================================================================


def png_file(path, seed):
    from PIL import Image

    array = np.random.default_rng(seed).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    Image.fromarray(array).save(path)
    return array


def assert_regions_are_the_predictors(regions, mixtures, mean, sigma, mode_atol: float):
    """An answer's `regions` (JSON dicts) against the predictor: every mode within `mode_atol`
    of `predict_mixture`'s, the moment-matched region within 1e-5 of `predict`'s."""
    for t, region in enumerate(regions):
        assert len(region["modes"]) == K
        for mode, (w, m, s) in zip(region["modes"], mixtures[t], strict=True):
            assert mode["weight"] == pytest.approx(w, abs=mode_atol)
            np.testing.assert_allclose(mode["mean"], m, atol=mode_atol)
            assert mode["sigma"] == pytest.approx(s, abs=mode_atol)
        np.testing.assert_allclose(region["mean"], mean[0, t].numpy(), atol=1e-5)
        assert region["sigma"] == pytest.approx(float(sigma[0, t]), abs=1e-5)


def test_predict_command_prints_plots_and_writes_the_modes(mixture, predictor, tmp_path, capsys):
    array = png_file(tmp_path / "photo.png", seed=11)
    flags = ["--export", str(mixture["export"]), "--image", str(tmp_path / "photo.png")]
    flags += ["--out", str(tmp_path / "plot.png"), "--json", str(tmp_path / "answer.json")]
    assert predict_cli.main([*flags, "--task", TASKS[0], "--task", TASKS[2]]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[1].startswith(f"  {TASKS[0]!r}: stand") and lines[1].endswith("(moment-matched)")
    assert [line.split(",")[0] for line in lines[2:5]] == [f"      mode {k}" for k in (1, 2, 3)]
    answer = json.loads((tmp_path / "answer.json").read_text())
    assert answer["frame"] == answers.FRAME and len(answer["regions"]) == 2
    mixtures = predictor.predict_mixture(array, [TASKS[0], TASKS[2]])[0]
    mean, sigma = predictor.predict(array, [TASKS[0], TASKS[2]])
    assert_regions_are_the_predictors(answer["regions"], mixtures, mean, sigma, mode_atol=1e-6)
    assert (tmp_path / "plot.png").stat().st_size > 10_000


def test_predict_command_of_one_mode_answers_without_modes(unimodal, tmp_path, capsys):
    png_file(tmp_path / "photo.png", seed=12)
    flags = ["--export", str(unimodal["export"]), "--image", str(tmp_path / "photo.png")]
    flags += ["--out", str(tmp_path / "plot.png"), "--json", str(tmp_path / "answer.json")]
    assert predict_cli.main([*flags, "--task", TASKS[0]]) == 0
    out = capsys.readouterr().out
    assert "mode 1" not in out and "moment-matched" not in out
    (region,) = json.loads((tmp_path / "answer.json").read_text())["regions"]
    assert set(region) == {"task", "mean", "sigma"}
    # A --json that cannot be written is refused before the model loads, like --out.
    (tmp_path / "folder").mkdir()
    bad = [*flags[:-1], str(tmp_path / "folder"), "--task", TASKS[0]]
    assert predict_cli.main(bad) == 2
    assert "--json" in capsys.readouterr().err


def test_predict_command_runs_without_jax(mixture, tmp_path):
    png_file(tmp_path / "photo.png", seed=13)
    code = (
        "import sys\n"
        "for name in ('jax', 'jaxlib', 'flax', 'optax', 'orbax'):\n"
        "    sys.modules[name] = None\n"
        "from slapjax.export import predict_cli\n"
        "sys.exit(predict_cli.main(sys.argv[1:]))\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code, "--export", str(mixture["export"]), "--image",
         str(tmp_path / "photo.png"), "--out", str(tmp_path / "p.png"), "--task", "cut bread"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert "mode 3, weight" in res.stdout


def ready_client(export):
    asgi_app, service = create_app(Options(export=str(export), max_batch=4))
    client = TestClient(asgi_app)
    client.__enter__()
    deadline = time.monotonic() + 120
    while client.get("/healthz").status_code != 200:
        assert service.state in ("loading", "ready") and time.monotonic() < deadline, service.error
        time.sleep(0.05)
    return client


def post(client, data: bytes, tasks, route="/v1/predict", **extra):
    import base64

    body = {"image": base64.b64encode(data).decode(), "tasks": tasks, **extra}
    return client.post(route, json=body)


def test_the_service_answers_every_mode(mixture, predictor, tmp_path):
    import io

    from PIL import Image

    array = np.random.default_rng(14).integers(0, 256, (40, 40, 3), dtype=np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    client = ready_client(mixture["export"])
    try:
        assert client.get("/healthz").json()["modes"] == K
        reply = post(client, buffer.getvalue(), TASKS)
        assert reply.status_code == 200, reply.text
        regions = reply.json()["regions"]
        mixtures = predictor.predict_mixture(array, TASKS)[0]
        mean, sigma = predictor.predict(array, TASKS)
        for t, region in enumerate(regions):
            assert region["task"] == TASKS[t]
            assert sum(m["weight"] for m in region["modes"]) == pytest.approx(1.0, abs=1e-6)
        assert_regions_are_the_predictors(regions, mixtures, mean, sigma, mode_atol=1e-5)
        # The task obstacle bounds the modes (Algorithm 1 over them, as slapjax.obstacles).
        reply = post(client, buffer.getvalue(), TASKS[:2], "/v1/task-obstacle", sigma_bound=2.0)
        assert reply.status_code == 200, reply.text
        weight, mu, spread = (t[0].numpy() for t in predictor.predict_modes(array, TASKS[:2]))
        expected = obstacles.task_obstacle(mu, spread, sigma_bound=2.0, weights=weight)
        assert reply.json()["area"] == pytest.approx(expected.area, rel=1e-4)
        single = obstacles.task_obstacle(mean[0, :2].numpy(), sigma[0, :2].numpy(), 2.0)
        assert reply.json()["area"] != pytest.approx(single.area, rel=1e-3)
    finally:
        client.__exit__(None, None, None)


def test_the_service_of_one_mode_answers_as_before(unimodal):
    import io

    from PIL import Image

    predictor = tp.SlapPredictor.from_export(unimodal["export"])
    array = np.random.default_rng(15).integers(0, 256, (40, 40, 3), dtype=np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    client = ready_client(unimodal["export"])
    try:
        assert client.get("/healthz").json()["modes"] == 1
        reply = post(client, buffer.getvalue(), TASKS[:2])
        assert reply.status_code == 200, reply.text
        assert set(reply.json()) == {"frame", "regions"}
        mean, sigma = predictor.predict(array, TASKS[:2])
        for t, region in enumerate(reply.json()["regions"]):
            assert set(region) == {"task", "mean", "sigma"}
            np.testing.assert_allclose(region["mean"], mean[0, t].numpy(), atol=1e-6)
            assert region["sigma"] == pytest.approx(float(sigma[0, t]), abs=1e-6)
    finally:
        client.__exit__(None, None, None)
