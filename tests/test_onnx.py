"""The ONNX export and its onnxruntime predictor: the graphs equal JAX within 1e-4 (K = 1 and
K = 3), the onnx predictor answers as the torch predictor does (the same regions within 1e-4,
the same error messages), the folder holds each weight once, broken graphs are named, and the
predict command runs on onnxruntime without torch.

The exports are conftest's `smoke_onnx` (`--format both` of the one-step smoke run) and
`k3_onnx` (`--format onnx` of the K = 3 run): each was checked against JAX by the exporter
before it was renamed into place; here it is checked again, on other images and tasks.
"""

import base64
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import onnx
import pytest
from PIL import Image

from slapjax.export import export_folder, predict_cli, writer
from slapjax.export import torch_predictor as tp
from slapjax.export.onnx_predictor import OnnxPredictor
from slapjax.run import Run

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The tolerance: onnxruntime against JAX, and against torch (two float32 programs of
# one model; measured about 1e-6 m on the smoke models).
PARITY = 1e-4
TASKS = [
    "turn on the stove",
    "Wash   the DISHES!!",
    "don’t touch the café’s knife &amp; fork",
    " ".join(["open the fridge"] * 30),  # longer than the context: truncated
]


def images(size, n, seed, shape=None):
    shape = shape or (size, size)
    return np.random.default_rng(seed).integers(0, 256, (n, *shape, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def k1(smoke_run, smoke_onnx):
    run = Run.from_workdir(str(smoke_run["workdir"]))
    return dict(run=run, onnx=OnnxPredictor.from_export(smoke_onnx),
                torch=tp.SlapPredictor.from_export(smoke_onnx), export=smoke_onnx)  # fmt: skip


@pytest.fixture(scope="module")
def k3(k3_run, k3_onnx):
    run = Run.from_workdir(str(k3_run["workdir"]))
    return dict(run=run, onnx=OnnxPredictor.from_export(k3_onnx), export=k3_onnx,
                torch=tp.SlapPredictor.from_export(k3_run["export"]),
                torch_export=k3_run["export"])  # fmt: skip


@pytest.fixture(params=["k1", "k3"])
def model(request):
    return request.getfixturevalue(request.param)


# =============================================================================
# onnxruntime against JAX
# =============================================================================


def test_onnxruntime_matches_jax_within_1e4(model):
    run, predictor = model["run"], model["onnx"]
    assert predictor.modes == run.modes
    batch = images(run.image_size, 3, seed=11)
    ref_w, ref_mu, ref_sigma = run.predict_modes(batch, TASKS)
    weight, mean, sigma = predictor.predict_modes(batch, TASKS)
    assert isinstance(mean, np.ndarray) and mean.dtype == np.float32
    assert mean.shape == (3, len(TASKS), run.modes, 3)
    np.testing.assert_allclose(weight, ref_w, rtol=0, atol=PARITY)
    np.testing.assert_allclose(mean, ref_mu, rtol=0, atol=PARITY)
    np.testing.assert_allclose(sigma, ref_sigma, rtol=0, atol=PARITY)
    ref_mean, ref_spread = run.predict(batch, TASKS)  # K = 3: the moment-matched regions
    got_mean, got_spread = predictor.predict(batch, TASKS)
    assert got_mean.shape == (3, len(TASKS), 3) and got_spread.shape == (3, len(TASKS))
    np.testing.assert_allclose(got_mean, ref_mean, rtol=0, atol=PARITY)
    np.testing.assert_allclose(got_spread, ref_spread, rtol=0, atol=PARITY)
    # Tasks and images differ in the answers (a constant graph would pass nothing above).
    assert np.abs(mean[0, 0] - mean[1, 0]).max() > 1e-3
    assert np.abs(mean[0, 0] - mean[0, 1]).max() > 1e-3
    if run.modes > 1:
        assert np.abs(mean[..., 0, :] - mean[..., 1, :]).max() > 1e-3


def test_the_graphs_are_checked_onnx_and_say_how_they_were_made(model):
    folder = model["export"]
    spec = json.loads((folder / "onnx" / "onnx.json").read_text())
    assert spec["modes"] == model["run"].modes
    for name in ("image", "text"):
        graph = onnx.load(str(folder / "onnx" / f"{name}.onnx"))
        onnx.checker.check_model(graph, full_check=True)
        assert [o.name for o in graph.graph.output] == spec[name]["outputs"]
        assert spec[name]["exporter"] == "torch.onnx.export(dynamo=True)"
        assert not list(folder.glob("onnx/*.data")), "weights outside the graphs"
    regions = ["mean", "sigma"] if model["run"].modes == 1 else ["weight", "mean", "sigma"]
    assert spec["image"]["outputs"] == ["image_embeddings", *regions]


# =============================================================================
# The onnx predictor against the torch predictor
# =============================================================================


def test_onnx_predictor_answers_as_the_torch_predictor(model):
    onnx_p, torch_p = model["onnx"], model["torch"]
    size = onnx_p.image_size
    photos = list(images(size, 2, seed=12, shape=(45, 60)))  # not square: resized, cropped
    for call in ("predict", "predict_modes"):
        got = getattr(onnx_p, call)(photos, TASKS)
        ref = getattr(torch_p, call)(photos, TASKS)
        assert len(got) == len(ref)
        for a, b in zip(got, ref, strict=True):
            assert a.shape == tuple(b.shape)
            np.testing.assert_allclose(a, b.numpy(), rtol=0, atol=PARITY)
    mixture = onnx_p.predict_mixture(photos[0], TASKS[:2])
    expected = torch_p.predict_mixture(photos[0], TASKS[:2])
    for got_modes, ref_modes in zip(mixture[0], expected[0], strict=True):
        assert len(got_modes) == len(ref_modes) == onnx_p.modes
        for (w, m, s), (rw, rm, rs) in zip(got_modes, ref_modes, strict=True):
            assert abs(w - rw) <= PARITY and abs(s - rs) <= PARITY
            np.testing.assert_allclose(m, rm, rtol=0, atol=PARITY)
    # The service's entry point: each image its own list of tasks.
    lists = [TASKS[:1], TASKS[1:]]
    for got, ref in zip(onnx_p.predict_each(np.stack(photos), lists),
                        torch_p.predict_each(np.stack(photos), lists), strict=True):  # fmt: skip
        for a, b in zip(got, ref, strict=True):
            np.testing.assert_allclose(a, b.numpy(), rtol=0, atol=PARITY)
    # Fused views (numpy throughout): the same fusion of the same modes.
    poses = np.stack([np.eye(4), np.eye(4)])
    poses[1, :3, 3] = [0.5, 0.0, 0.0]
    for a, b in zip(onnx_p.predict_fused(photos, poses, TASKS[:2]),
                    torch_p.predict_fused(photos, poses, TASKS[:2]), strict=True):  # fmt: skip
        np.testing.assert_allclose(a, b.numpy(), rtol=0, atol=PARITY)
    # The embeddings, and each string embedded once.
    np.testing.assert_allclose(onnx_p.image_embeddings(photos),
                               torch_p.image_embeddings(photos).numpy(), atol=PARITY)  # fmt: skip
    np.testing.assert_array_equal(onnx_p.token_ids(TASKS), torch_p.token_ids(TASKS).numpy())


def error_of(call):
    try:
        call()
    except Exception as e:
        return type(e).__name__, str(e)
    raise AssertionError("no error")


BAD_CALLS = {
    "empty task": lambda p, x: p.predict(x, ["wash", ""]),
    "blank once cleaned": lambda p, x: p.predict(x, ["wash", "&nbsp;"]),
    "no tasks": lambda p, x: p.predict(x, []),
    "ragged task lists": lambda p, x: p.predict(np.stack([x, x]), [["a"], ["b", "c"]]),
    "float image": lambda p, x: p.predict(x.astype(np.float32), ["wash"]),
    "grey image": lambda p, x: p.predict(x[..., 0], ["wash"]),
    "not an image": lambda p, x: p.predict(3, ["wash"]),
    "no such file": lambda p, x: p.predict("/nowhere/kitchen.png", ["wash"]),
    "empty text": lambda p, x: p.text_embeddings(["ok", " "]),
    "each: empty list": lambda p, x: p.predict_each(np.stack([x, x]), [["a"], []]),
    "each: counts": lambda p, x: p.predict_each(np.stack([x, x]), [["a"]]),
    "fused: poses": lambda p, x: p.predict_fused([x, x], np.eye(4)[None], ["a"]),
}


@pytest.mark.parametrize("name", BAD_CALLS)
def test_bad_input_gets_the_torch_predictors_error(k1, name):
    x = images(k1["onnx"].image_size, 1, seed=13)[0]
    got = error_of(lambda: BAD_CALLS[name](k1["onnx"], x))
    assert got == error_of(lambda: BAD_CALLS[name](k1["torch"], x))


def test_a_non_finite_region_gets_the_torch_predictors_error(k1, monkeypatch):
    x = images(k1["onnx"].image_size, 2, seed=14)
    onnx_p, torch_p = k1["onnx"], k1["torch"]
    graph, head = onnx_p._image_graph, torch_p.head.forward

    def nan_graph(pixels, e_l):
        out = graph(pixels, e_l)
        out[1][1, 1] = np.nan  # image 1, task 1: every coordinate of its mean
        return out

    def nan_head(e_v, e_l):
        mean, sigma = head(e_v, e_l)
        mean = mean.clone()
        mean[1, 1] = float("nan")
        return mean, sigma

    monkeypatch.setattr(onnx_p, "_image_graph", nan_graph)
    monkeypatch.setattr(torch_p.head, "forward", nan_head)
    got = error_of(lambda: onnx_p.predict(x, ["wash", "cut bread"]))
    assert got[0] == "NonFiniteError" and "image 1, task 'cut bread'" in got[1]
    assert got == error_of(lambda: torch_p.predict(x, ["wash", "cut bread"]))


# =============================================================================
# The folder
# =============================================================================


def test_onnx_folder_holds_each_weight_once(smoke_onnx, k3_onnx, smoke_run):
    # --format both: the torch folder as --format torch writes it, plus onnx/.
    torch_manifest = json.loads((smoke_run["export"] / "manifest.json").read_text())
    both = json.loads((smoke_onnx / "manifest.json").read_text())
    assert "formats" not in torch_manifest and both["formats"] == ["torch", "onnx"]
    assert set(both["files"]) == set(tp.REQUIRED_FILES) | set(export_folder.ONNX_FILES)
    for name in tp.REQUIRED_FILES:  # the same bytes (one trained checkpoint, one writer)
        if name.endswith(".safetensors"):
            assert both["files"][name] == torch_manifest["files"][name], name
    assert not (smoke_run["export"] / "onnx").exists()
    # The graphs hold what the torch weights hold, once (the issue: under 1.1x).
    weights = sum((smoke_onnx / n).stat().st_size for n in tp.REQUIRED_FILES
                  if n.endswith(".safetensors"))  # fmt: skip
    graphs = sum(p.stat().st_size for p in (smoke_onnx / "onnx").glob("*.onnx"))
    assert graphs < 1.1 * weights, (graphs, weights)
    # --format onnx: the graphs and the json files, no torch weights; torch says where to go.
    assert sorted(p.name for p in k3_onnx.iterdir()) == [
        "README.md", "head.json", "manifest.json", "onnx", "preprocess.json"
    ]  # fmt: skip
    assert json.loads((k3_onnx / "manifest.json").read_text())["formats"] == ["onnx"]
    with pytest.raises(tp.ExportError, match="holds the onnx format only, not torch; read it "
                       r"with --backend onnxruntime"):  # fmt: skip
        tp.SlapPredictor.from_export(k3_onnx)
    with pytest.raises(tp.ExportError, match="holds the torch format only, not onnx"):
        OnnxPredictor.from_export(smoke_run["export"])


def test_broken_graphs_are_named(smoke_onnx, tmp_path):
    folder = tmp_path / "broken"
    shutil.copytree(smoke_onnx, folder)
    graph = folder / "onnx" / "image.onnx"
    data = bytearray(graph.read_bytes())
    data[len(data) // 2] ^= 0xFF
    graph.write_bytes(bytes(data))
    with pytest.raises(tp.ExportError, match=r"image\.onnx: corrupted \(sha256 differs"):
        OnnxPredictor.from_export(folder)
    graph.write_bytes(b"not a graph")
    writer.write_manifest(folder, ("torch", "onnx"))  # the manifest agrees: onnxruntime refuses
    with pytest.raises(tp.ExportError, match=r"image\.onnx: onnxruntime cannot load this graph"):
        OnnxPredictor.from_export(folder)
    # A graph of another model (the text graph in the image's place): its inputs are named.
    shutil.copy(folder / "onnx" / "text.onnx", graph)
    writer.write_manifest(folder, ("torch", "onnx"))
    with pytest.raises(tp.ExportError, match=r"image\.onnx: inputs \['input_ids'\]"):
        OnnxPredictor.from_export(folder)
    (folder / "onnx" / "text.onnx").unlink()
    with pytest.raises(tp.ExportError, match=r"text\.onnx: missing"):
        OnnxPredictor.from_export(folder)
    with pytest.raises(ValueError, match="device 'tpu': the onnxruntime backend runs on cpu"):
        OnnxPredictor.from_export(smoke_onnx, device="tpu")


def test_a_failed_onnx_check_leaves_no_folder(smoke_run, tmp_path, monkeypatch):
    real = writer.verify

    def verify(*args, **kwargs):
        if args[6:7] == ("onnx",):
            raise tp.ExportError("the onnxruntime predictor disagrees with JAX beyond 0.0001")
        return real(*args, **kwargs)

    monkeypatch.setattr(writer, "verify", verify)
    out = tmp_path / "export"
    with pytest.raises(tp.ExportError, match="onnxruntime predictor disagrees"):
        writer.export_run(smoke_run["workdir"], out, format="onnx")
    assert not out.exists() and not list(tmp_path.iterdir())  # no temporary folder either


# =============================================================================
# The predict command on onnxruntime
# =============================================================================

NO_TORCH = """
import sys
BANNED = ("torch", "transformers", "jax", "flax")
class Banned:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BANNED:
            raise ImportError(f"{name}: the onnxruntime backend must not import it")
sys.meta_path.insert(0, Banned())
from slapjax.export import predict_cli
sys.exit(predict_cli.main(sys.argv[1:]))
"""


def test_predict_command_on_onnxruntime_answers_as_on_torch(k3, tmp_path, capsys):
    photo = images(32, 1, seed=15, shape=(48, 64))[0]
    Image.fromarray(photo).save(tmp_path / "photo.png")
    argv = ["--export", str(k3["export"]), "--image", str(tmp_path / "photo.png"),
            "--task", "turn on the stove", "--task", "get a plate"]  # fmt: skip
    res = subprocess.run(
        [sys.executable, "-c", NO_TORCH, *argv, "--backend", "onnxruntime",
         "--out", str(tmp_path / "plot.png"), "--json", str(tmp_path / "onnx.json")],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert "'turn on the stove': stand" in res.stdout and "mode 3, weight" in res.stdout
    got = json.loads((tmp_path / "onnx.json").read_text())
    torch_argv = ["--export", str(k3["torch_export"]), *argv[2:]]
    json_out = tmp_path / "torch.json"
    assert predict_cli.main([*torch_argv, "--out", str(tmp_path / "p.png"), "--json",
                             str(json_out)]) == 0  # fmt: skip
    ref = json.loads(json_out.read_text())
    for a, b in zip(got["regions"], ref["regions"], strict=True):
        assert a["task"] == b["task"] and len(a["modes"]) == len(b["modes"]) == 3
        np.testing.assert_allclose(a["mean"], b["mean"], rtol=0, atol=PARITY)
        for ma, mb in zip(a["modes"], b["modes"], strict=True):
            np.testing.assert_allclose(ma["mean"], mb["mean"], rtol=0, atol=PARITY)
            assert abs(ma["weight"] - mb["weight"]) <= PARITY
    # An export without graphs: one line, exit 2.
    capsys.readouterr()
    assert predict_cli.main([*torch_argv, "--backend", "onnxruntime"]) == 2
    assert "holds the torch format only, not onnx" in capsys.readouterr().err


def test_the_torchscript_exporter_is_the_fallback(k1, tmp_path, monkeypatch):
    import torch

    from slapjax.export import export_onnx

    folder = tmp_path / "fallback"
    shutil.copytree(k1["export"], folder)
    real = torch.onnx.export

    def no_dynamo(*args, **kwargs):
        if kwargs.get("dynamo", True):
            raise RuntimeError("this model does not export with torch.export\n(detail)")
        return real(*args, **kwargs)

    monkeypatch.setattr(torch.onnx, "export", no_dynamo)
    spec = export_onnx.export_graphs(k1["torch"], folder / "onnx")
    for name in ("image", "text"):
        assert spec[name]["exporter"] == "torch.onnx.export(dynamo=False) (TorchScript)"
        assert spec[name]["why_not_dynamo"] == (
            "RuntimeError: this model does not export with torch.export"
        )
    assert json.loads((folder / "onnx" / "onnx.json").read_text()) == spec
    writer.write_manifest(folder, ("torch", "onnx"))
    fallback = OnnxPredictor.from_export(folder)
    photos = images(fallback.image_size, 3, seed=16, shape=(40, 50))
    lists = [TASKS[:1], TASKS, TASKS[1:3]]  # dynamic batch and task axes
    for got, ref in zip(fallback.predict_each(photos, lists),
                        k1["torch"].predict_each(photos, lists), strict=True):  # fmt: skip
        for a, b in zip(got, ref, strict=True):
            np.testing.assert_allclose(a, b.numpy(), rtol=0, atol=PARITY)


def test_the_onnxruntime_service_answers_every_mode_as_torch(k3):
    import io
    import time

    from starlette.testclient import TestClient

    from slapjax.export.serving.app import Options, create_app

    array = images(32, 1, seed=17, shape=(40, 40))[0]
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    asgi_app, service = create_app(Options(export=str(k3["export"]), backend="onnxruntime"))
    with TestClient(asgi_app) as client:
        deadline = time.monotonic() + 120
        while client.get("/healthz").status_code != 200:
            # it may turn ready between the /healthz answer and this look
            assert service.state in ("loading", "ready"), service.error
            assert time.monotonic() < deadline
            time.sleep(0.05)
        health = client.get("/healthz").json()
        assert health["backend"] == "onnxruntime" and health["modes"] == 3
        assert 'slap_backend_info{backend="onnxruntime",device="cpu"} 1.0' in (
            client.get("/metrics").text
        )
        body = {"image": base64.b64encode(buffer.getvalue()).decode(), "tasks": TASKS}
        reply = client.post("/v1/predict", json=body)
        assert reply.status_code == 200, reply.text
        expected = k3["torch"].predict_mixture(array, TASKS)[0]
        mean, sigma = k3["torch"].predict(array, TASKS)
        for t, region in enumerate(reply.json()["regions"]):
            assert region["task"] == TASKS[t]
            np.testing.assert_allclose(region["mean"], mean[0, t].numpy(), rtol=0, atol=PARITY)
            assert abs(region["sigma"] - float(sigma[0, t])) <= PARITY
            for mode, (w, m, s) in zip(region["modes"], expected[t], strict=True):
                assert abs(mode["weight"] - w) <= PARITY and abs(mode["sigma"] - s) <= PARITY
                np.testing.assert_allclose(mode["mean"], m, rtol=0, atol=PARITY)
        reply = client.post("/v1/predict", json={**body, "tasks": ["a", "&nbsp;"]})
        assert reply.status_code == 422 and reply.json()["error"].startswith("tasks[1]: empty")
