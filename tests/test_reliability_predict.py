"""Reliability of the torch side (issue 19): no NaN weight loads and no NaN region is returned
or printed, empty tasks are refused wherever a task string enters, and every bad input to
`python -m slapjax predict` is one line on stderr, a non-zero exit and no file written.

The export is the session's one-step smoke run (tests/conftest.py); the broken
exports are copies with their manifest rewritten, so only the deeper check can catch them.
"""

import functools
import io
import json
import os
import re
import shutil
import struct
import subprocess
import sys
import zlib

import numpy as np
import pytest
import torch
from image_fixture import png16, widened
from PIL import Image
from safetensors.torch import load_file, save_file

from slapjax import run as run_lib
from slapjax.export import predict_cli, writer
from slapjax.export import torch_predictor as tp
from slapjax.export.serving.inputs import Limits

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CLIP_WEIGHTS = "clip/model.safetensors"
TASKS = ["turn on the stove", "wash the dishes"]


def edited_export(smoke_run, folder, file, name, change):
    """A copy of the export with tensor `name` of `file` changed in place; manifest rewritten."""
    shutil.copytree(smoke_run["export"], folder)
    path = folder / file
    tensors = load_file(str(path))
    change(tensors[name])
    save_file(tensors, str(path), metadata={"format": "pt"})
    writer.write_manifest(folder)
    return folder


def set_first(value):
    return lambda t: t.view(-1)[:1].fill_(value)


@pytest.fixture(scope="module")
def overflowing(smoke_run, tmp_path_factory):
    """Every weight finite, every region not: the head's last layer at 3e38 overflows."""
    folder = tmp_path_factory.mktemp("overflow") / "export"
    return edited_export(
        smoke_run, folder, "head.safetensors", "out.weight", lambda t: t.fill_(3e38)
    )


def images(smoke_run, n, seed=0):
    size = smoke_run["clip_config"].vision.image_size
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


# =============================================================================
# Non-finite weights and regions
# =============================================================================


@pytest.mark.parametrize(
    "file, name, value",
    [
        (CLIP_WEIGHTS, "vision_model.encoder.layers.0.mlp.fc1.weight", float("nan")),
        (CLIP_WEIGHTS, "text_model.embeddings.token_embedding.weight", float("inf")),
        (CLIP_WEIGHTS, "vision_model.embeddings.class_embedding", float("-inf")),
        ("head.safetensors", "norm_1.weight", float("nan")),
    ],
)
def test_a_non_finite_weight_is_refused_on_load_naming_file_and_tensor(
    smoke_run, tmp_path, file, name, value
):
    folder = edited_export(smoke_run, tmp_path / "nan", file, name, set_first(value))
    pattern = rf"{file}: tensor '{name}' holds 1 non-finite value\(s\) \(NaN or infinity\)"
    with pytest.raises(tp.ExportError, match=pattern):
        tp.SlapPredictor.from_export(folder)


def test_no_non_finite_region_is_returned(smoke_run, overflowing, tmp_path):
    predictor = tp.SlapPredictor.from_export(overflowing)  # its weights are all finite
    batch = images(smoke_run, 3)
    with pytest.raises(tp.NonFiniteError, match=r"^image 0, task 'turn on the stove': the model "
                       r"gave a non-finite region \(mean \[") as error:  # fmt: skip
        predictor.predict(batch, TASKS)
    assert (error.value.image, error.value.task) == ("image 0", "turn on the stove")
    assert "6 of 6 (image, task) pairs are non-finite, none is returned" in str(error.value)
    Image.fromarray(batch[0]).save(tmp_path / "kitchen.png")
    with pytest.raises(tp.NonFiniteError, match=r"^image 0 \(.*kitchen\.png\), task 'wash"):
        predictor.predict(tmp_path / "kitchen.png", ["wash the dishes"])
    with pytest.raises(tp.NonFiniteError, match=r"^image 0, task 'a'"):
        predictor.predict_each(batch[:2], [["a"], ["b", "c"]])


def test_only_the_non_finite_pair_is_named(smoke_predictor, smoke_run, monkeypatch):
    """A model finite for every pair but one (image 1, task 'b'): that pair is the one named."""
    real = smoke_predictor.head.forward

    def one_bad_pair(e_v, e_l):
        mean, sigma = real(e_v, e_l)
        sigma = sigma.clone()
        sigma[1, 1] = float("nan")
        return mean, sigma

    monkeypatch.setattr(smoke_predictor.head, "forward", one_bad_pair)
    with pytest.raises(tp.NonFiniteError, match=r"^image 1, task 'b': .* sigma nan\); 1 of 6"):
        smoke_predictor.predict(images(smoke_run, 3), ["a", "b"])


# =============================================================================
# Empty tasks
# =============================================================================

BLANK = ["", "   ", "\t\n", "&nbsp;", "\u3000", "&amp;nbsp;"]


@pytest.mark.parametrize("blank", BLANK)
def test_the_predictor_refuses_an_empty_task_naming_its_position(smoke_predictor, smoke_run, blank):
    image = images(smoke_run, 2)
    empty = re.escape(f"empty or only whitespace ({blank!r}); a task must be some text")
    with pytest.raises(ValueError, match=rf"^tasks\[1\]: {empty}$"):
        smoke_predictor.predict(image, ["wash the dishes", blank])
    with pytest.raises(ValueError, match=r"^tasks\[1\]\[0\]: empty"):
        smoke_predictor.predict(image, [["wash"], [blank]])
    with pytest.raises(ValueError, match=r"^task_lists\[0\]\[2\]: empty"):
        smoke_predictor.predict_each(image, [["a", "b", blank], ["c"]])
    with pytest.raises(ValueError, match=r"^texts\[0\]: empty"):
        smoke_predictor.text_embeddings([blank])
    with pytest.raises(ValueError, match=r"^tasks\[0\]: empty"):
        smoke_predictor.predict(image, blank)


def test_the_jax_run_refuses_an_empty_task(smoke_run):
    model = run_lib.Run(smoke_run["config"], smoke_run["clip_config"], smoke_run["params"])
    image = images(smoke_run, 1)
    for blank in BLANK:
        with pytest.raises(ValueError, match=r"^texts\[1\]: empty or only whitespace"):
            model.predict(image, ["wash the dishes", blank])
        with pytest.raises(ValueError, match=r"^texts\[0\]: empty or only whitespace"):
            model.text_embeddings([blank])


# =============================================================================
# The predict command: every bad input, one line
# =============================================================================


def png_claiming(width: int, height: int) -> bytes:
    """A PNG whose header says width x height, holding a few bytes of image data (valid CRCs)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)  # 8-bit RGB
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(b"\x00" * 64))
        + chunk(b"IEND", b"")
    )


@pytest.fixture(scope="module")
def inputs(smoke_run, overflowing, tmp_path_factory):
    """A folder with the good and bad inputs of the table; the command runs in it."""
    root = tmp_path_factory.mktemp("predict_cli")
    photo = np.random.default_rng(5).integers(0, 256, (60, 80, 3), dtype=np.uint8)
    Image.fromarray(photo).save(root / "photo.png")
    Image.fromarray(photo[:1, :1]).save(root / "tiny.png")
    Image.fromarray(photo[:8, :40]).save(root / "thin.png")
    (root / "bomb.png").write_bytes(png_claiming(30000, 30000))
    # Over PIL's limit but under twice it: PIL only warns, this command refuses it too.
    (root / "warned.png").write_bytes(png_claiming(10000, 10000))
    (root / "truncated.png").write_bytes((root / "photo.png").read_bytes()[:200])
    (root / "notes.txt").write_text("not an image")
    # Modes with no safe 8-bit reading (slapjax.images): floats past [0, 1], 32-bit integers.
    Image.fromarray(np.linspace(0, 4, 60 * 80, dtype=np.float32).reshape(60, 80)).save(
        root / "radiance.tiff"
    )
    Image.fromarray(photo[..., 0].astype(np.int32) * 1000).save(root / "counts.tiff")
    (root / "plots").mkdir()
    nan = edited_export(
        smoke_run, root / "nan_export", CLIP_WEIGHTS, "text_model.final_layer_norm.weight",
        set_first(float("nan")),
    )  # fmt: skip
    return dict(root=root, export=smoke_run["export"], nan=nan, overflowing=overflowing)


def snapshot(folder) -> dict:
    return {
        str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in sorted(folder.rglob("*"))
    }


def predict(inputs, *flags, image="photo.png", tasks=TASKS, export=None, out="plots/p.png"):
    argv = ["--export", str(export or inputs["export"]), "--image", image]
    argv += [f for t in tasks for f in ("--task", t)]
    argv += ["--out", out] if out is not None else []
    return [*argv, *flags]


def bad(what, change, pattern, marks=()):
    return pytest.param(change, pattern, id=what, marks=marks)


CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
BAD = [
    bad("empty task", dict(tasks=["wash", ""]),
        r"^error: --task 2 of 2: empty or only whitespace \(''\); give the task as text$"),
    bad("blank task", dict(tasks=["  \t "]), r"^error: --task 1 of 1: empty or only whitespace"),
    bad("entity-only task", dict(tasks=["&nbsp;"]), r"^error: --task 1 of 1: empty"),
    bad("decompression bomb", dict(image="bomb.png"),
        r"^error: bomb\.png: refused before decoding, more pixels than "
        r"PIL\.Image\.MAX_IMAGE_PIXELS = \d+ \(Image size \(900000000 pixels\)"),
    bad("over PIL's warning limit", dict(image="warned.png"),
        r"^error: warned\.png: refused before decoding, more pixels than "
        r"PIL\.Image\.MAX_IMAGE_PIXELS"),
    bad("1x1 image", dict(image="tiny.png"),
        r"^error: tiny\.png: 1x1 is too small; the shorter side must be at least 16 pixels "
        r"\(small images are refused, not upsampled\)$"),
    bad("8x40 image", dict(image="thin.png"), r"^error: thin\.png: 40x8 is too small"),
    bad("truncated image", dict(image="truncated.png"),
        r"^error: truncated\.png: cannot (read|decode) the image"),
    bad("not an image", dict(image="notes.txt"), r"^error: notes\.txt: cannot read the image"),
    bad("float image past [0, 1]", dict(image="radiance.tiff"),
        r"^error: radiance\.tiff: mode 'F': float pixels from 0 to 4, outside \[0, 1\]; no safe "
        r"8-bit scaling"),
    bad("32-bit integer image", dict(image="counts.tiff"),
        r"^error: counts\.tiff: mode 'I': 32-bit integer pixels, whose range is unknown"),
    bad("missing image", dict(image="nowhere.png"),
        r"^error: nowhere\.png: cannot read the image"),
    bad("--out a folder", dict(out="plots"), r"^error: --out plots: is a folder"),
    bad("--out under a file", dict(out="notes.txt/p.png"),
        r"^error: --out notes\.txt/p\.png: .*notes\.txt is a file, not a folder$"),
    bad("--out unknown format", dict(out="plots/p.xyz"),
        r"^error: --out plots/p\.xyz: unknown plot format 'xyz' \(known: .*png"),
    bad("--device cuda without CUDA", dict(flags=["--device", "cuda"]),
        r"^error: device 'cuda': cuda is not available on this machine", marks=CUDA),
    bad("--device nonsense", dict(flags=["--device", "toaster"]),
        r"^error: device 'toaster': not a torch device"),
    bad("missing export", dict(export="nowhere"),
        r"^error: nowhere: export folder does not exist"),
    bad("NaN CLIP weight", dict(export="nan"),
        r"^error: .*nan_export/clip/model\.safetensors: tensor "
        r"'text_model\.final_layer_norm\.weight' holds 1 non-finite value"),
    bad("non-finite region", dict(export="overflowing"),
        r"^error: photo\.png: image 0, task 'turn on the stove': the model gave a non-finite "
        r"region"),
]  # fmt: skip


@pytest.mark.parametrize("change, pattern", BAD)
def test_every_bad_input_is_one_line_and_writes_nothing(inputs, change, pattern):
    change = dict(change)
    flags = change.pop("flags", [])
    if change.get("export") in ("nan", "overflowing"):
        change["export"] = inputs[change["export"]]
    root = inputs["root"]
    before = snapshot(root)
    env = {**os.environ, "PYTHONPATH": REPO}
    done = subprocess.run(
        [sys.executable, "-m", "slapjax", "predict", *predict(inputs, *flags, **change)],
        cwd=root, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    lines = done.stderr.strip().splitlines()
    assert done.returncode != 0, done.stdout
    assert 1 <= len(lines) <= 3, done.stderr
    assert any(re.search(pattern, line) for line in lines), done.stderr
    assert "nan" not in done.stdout.lower() and "stand" not in done.stdout, done.stdout
    assert snapshot(root) == before  # no new or changed file, no plot, no folder


def test_the_good_input_still_plots(inputs):
    root = inputs["root"]
    done = subprocess.run(
        [sys.executable, "-m", "slapjax", "predict", *predict(inputs, out="plots/new/p.png")],
        cwd=root, env={**os.environ, "PYTHONPATH": REPO}, capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "'wash the dishes': stand" in done.stdout and (root / "plots/new/p.png").is_file()
    shutil.rmtree(root / "plots/new")


def test_a_16_bit_png_predicts_as_its_8_bit_copy(inputs, smoke_predictor, tmp_path, monkeypatch):
    """`predict` and the predictor read a 16-bit PNG as its 8-bit copy, not clipped to white."""
    photo = np.random.default_rng(6).integers(0, 256, (60, 80, 3), dtype=np.uint8)
    gray = photo[..., 1]
    files = {
        "gray8.png": encode_png(gray),
        "gray16.png": png16(widened(gray, seed=1)),
        "colour8.png": encode_png(photo),
        "colour16.png": png16(widened(photo, seed=2)),
        "float.tiff": None,  # the 8-bit colour photo as [0, 1] floats, one channel
    }
    for name, data in files.items():
        if data is not None:
            (tmp_path / name).write_bytes(data)
    Image.fromarray(gray.astype(np.float32) / 255).save(tmp_path / "float.tiff")
    monkeypatch.chdir(tmp_path)

    @functools.cache
    def answer(name):  # `python -m slapjax predict --json`'s regions: [task, (x, y, z, sigma)]
        json_path = tmp_path / f"{name}.json"
        argv = predict(inputs, "--json", str(json_path), image=name, out=f"{name}_plot.png")
        assert predict_cli.main(argv) == 0
        regions = json.loads(json_path.read_text())["regions"]
        return np.array([r["mean"] + [r["sigma"]] for r in regions])

    for sixteen, eight in [("gray16.png", "gray8.png"), ("colour16.png", "colour8.png"),
                           ("float.tiff", "gray8.png")]:  # fmt: skip
        expected = answer(eight)
        np.testing.assert_allclose(answer(sixteen), expected, rtol=0, atol=1e-3, err_msg=sixteen)
        mean, sigma = smoke_predictor.predict(tmp_path / sixteen, TASKS)  # a path, read alike
        np.testing.assert_allclose(mean[0].numpy(), expected[:, :3], rtol=0, atol=1e-3)
    Image.fromarray(np.full((60, 80, 3), 255, np.uint8)).save(tmp_path / "white.png")
    assert np.abs(answer("white.png") - answer("gray8.png")).max() > 1e-3  # clipping's answer


def encode_png(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    return buffer.getvalue()


def test_a_plot_that_fails_to_write_is_one_line(inputs, monkeypatch, capsys):
    def full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(predict_cli.files, "atomic_save_figure", full)
    monkeypatch.chdir(inputs["root"])
    before = snapshot(inputs["root"])
    assert predict_cli.main(predict(inputs)) == 2
    err = capsys.readouterr().err
    assert err == (
        "error: --out plots/p.png: cannot write the plot ([Errno 28] No space left on device)\n"
    )
    assert snapshot(inputs["root"]) == before


def test_the_minimum_image_side_is_the_services():
    assert predict_cli.MIN_IMAGE_SIDE == Limits().min_image_side
