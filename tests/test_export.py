"""Export for the PyTorch service: the folder, torch-vs-JAX parity, no JAX on the torch side,
clear errors for broken folders, atomic writes, and the predict command."""

import json
import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import transformers
from PIL import Image
from run_fixture import random_images
from safetensors.numpy import load_file, save_file

from slapjax import clip as clip_lib
from slapjax import model
from slapjax.export import cli as export_cli
from slapjax.export import torch_predictor as tp
from slapjax.export import writer

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TASKS = [
    "turn on the stove",
    "Wash   the DISHES!!",
    "don’t touch the café’s knife &amp; fork",  # ftfy and HTML cleaning
    " ".join(["open the fridge"] * 30),  # longer than the context: truncated
]
WORDS = "put the a pan pot on off stove sink fridge open close wash cut bread knife 3 eggs".split()
RANDOM_TASKS = [
    " ".join(np.random.default_rng(seed).choice(WORDS, size=n)) for seed, n in ((0, 4), (1, 9))
]
STRINGS = [*TASKS, "cut bread", "wash a pan", *RANDOM_TASKS]


@pytest.fixture(scope="module")
def jax_ref(smoke_run):
    """JAX outputs for 4 random images x STRINGS, in one jitted call (one compile).

    The head sees each (image, string) pair on its own, so any per-image task list is a
    gather from this grid.
    """
    params, clip_config = smoke_run["params"], smoke_run["clip_config"]
    head = model.head_from_config(smoke_run["config"])
    images = random_images(smoke_run, 4, seed=2)
    ids = clip_lib.tokenize(STRINGS)

    @jax.jit
    def reference(params, images, ids):
        pixels = model.preprocess_pixels(images, clip_config.vision.image_size)
        e_v = model.image_embeddings(params["clip"], clip_config, images)
        e_l = model.text_embeddings(params["clip"], clip_config, ids)
        grid = jnp.broadcast_to(e_l[None], (images.shape[0], *e_l.shape))
        mu, sigma = head.apply({"params": params["head"]}, e_v, grid)
        return dict(
            pixels=pixels,
            raw_v=clip_lib.encode_image(params["clip"], clip_config, pixels),
            raw_l=clip_lib.encode_text(params["clip"], clip_config, ids),
            e_l=e_l,
            mean=mu,
            sigma=sigma,
        )

    out = {k: np.array(v) for k, v in reference(params, images, ids).items()}
    return dict(images=images, ids=ids, **out)


# =============================================================================
# The folder
# =============================================================================


def test_folder_holds_the_trained_run(smoke_run):
    export = smoke_run["export"]
    names = sorted(str(p.relative_to(export)) for p in export.rglob("*") if p.is_file())
    assert names == sorted([*tp.REQUIRED_FILES, "manifest.json", "README.md"])
    # Nothing left beside it: the temporary build folder was renamed into place.
    assert sorted(p.name for p in export.parent.iterdir() if p.name.startswith(".")) == []
    # The exported CLIP is the run's, bit for bit: trained vision tower, frozen text tower.
    _, exported = clip_lib.load(export / "clip")
    for a, b in zip(
        jax.tree.leaves(exported), jax.tree.leaves(smoke_run["params"]["clip"]), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    spec = json.loads((export / "head.json").read_text())
    assert spec["layer_norm_eps"] == 1e-6 and spec["activation"] == "gelu_tanh"
    assert (spec["width"], spec["depth"]) == (64, 4)
    assert [layer["name"] for layer in spec["layers"]] == [
        "in_image", "in_text", "norm_0", "dense_1", "norm_1", "dense_2", "norm_2", "out"
    ]  # fmt: skip
    head = load_file(str(export / "head.safetensors"))
    np.testing.assert_array_equal(
        head["in_image.weight"], smoke_run["params"]["head"]["in_image"]["kernel"].T
    )
    assert "in_text.bias" not in head
    pre = json.loads((export / "preprocess.json").read_text())
    assert pre["image_size"] == 32 and pre["embeddings"]["l2_normalize"] is True
    assert oct(export.stat().st_mode & 0o777) == oct(0o755 & ~current_umask())


def current_umask():
    umask = os.umask(0)
    os.umask(umask)
    return umask


def test_transformers_clip_reproduces_jax_embeddings(smoke_run, jax_ref):
    clip_model, info = transformers.CLIPModel.from_pretrained(
        smoke_run["export"] / "clip", output_loading_info=True
    )
    assert not any(info[k] for k in ("missing_keys", "unexpected_keys", "mismatched_keys")), info
    clip_model.eval()
    with torch.no_grad():
        e_v = clip_model.get_image_features(
            pixel_values=torch.from_numpy(jax_ref["pixels"]).permute(0, 3, 1, 2)
        ).pooler_output
        e_l = clip_model.get_text_features(
            input_ids=torch.from_numpy(jax_ref["ids"]).long()
        ).pooler_output
    np.testing.assert_allclose(e_v.numpy(), jax_ref["raw_v"], atol=1e-4)
    np.testing.assert_allclose(e_l.numpy(), jax_ref["raw_l"], atol=1e-4)


# =============================================================================
# The torch predictor
# =============================================================================


def test_torch_predictor_matches_jax(smoke_predictor, jax_ref):
    images = jax_ref["images"]
    mean, sigma = smoke_predictor.predict(images, STRINGS)
    assert mean.shape == (4, len(STRINGS), 3) and sigma.shape == (4, len(STRINGS))
    assert isinstance(mean, torch.Tensor) and bool((sigma > 0).all())
    np.testing.assert_allclose(mean.numpy(), jax_ref["mean"], atol=1e-4)
    np.testing.assert_allclose(sigma.numpy(), jax_ref["sigma"], atol=1e-4)
    # One task list per image, and images as a list of PIL images.
    picks = [[0, 4], [5, 0]]
    pil = [Image.fromarray(a) for a in images[:2]]
    mean, sigma = smoke_predictor.predict(pil, [[STRINGS[t] for t in row] for row in picks])
    for b, row in enumerate(picks):
        np.testing.assert_allclose(mean[b].numpy(), jax_ref["mean"][b, row], atol=1e-4)
        np.testing.assert_allclose(sigma[b].numpy(), jax_ref["sigma"][b, row], atol=1e-4)


def test_tokens_match_the_trainer_and_text_is_embedded_once(smoke_predictor, monkeypatch):
    ids = smoke_predictor.token_ids(STRINGS).numpy()
    np.testing.assert_array_equal(ids, clip_lib.tokenize(STRINGS))
    smoke_predictor.text_embeddings(["turn on the stove"])  # cached whatever ran before this test
    calls = []
    real = smoke_predictor.clip.get_text_features
    monkeypatch.setattr(
        smoke_predictor.clip,
        "get_text_features",
        lambda input_ids: calls.append(len(input_ids)) or real(input_ids=input_ids),
    )
    smoke_predictor.text_embeddings(["a new task", "turn on the stove", "a new task"])
    smoke_predictor.text_embeddings(["a new task", "another new task"])
    assert calls == [1, 1]  # only the strings not yet cached, each once


def test_other_image_sizes_get_clip_preprocessing(smoke_predictor):
    image = np.random.default_rng(3).integers(0, 256, (45, 70, 3), dtype=np.uint8)
    np.testing.assert_allclose(
        smoke_predictor.pixels(image).permute(0, 2, 3, 1).numpy(),
        clip_lib.preprocess_images(image, smoke_predictor.image_size),
        atol=1e-6,
    )


NO_JAX = """
import sys
for name in ("jax", "jaxlib", "flax", "optax", "orbax"):
    sys.modules[name] = None  # `import jax` now raises ImportError
try:
    import jax
    raise SystemExit("jax was importable")
except ImportError:
    pass
import numpy as np
from slapjax.export.torch_predictor import SlapPredictor
from slapjax.export import predict_cli
export, images, out = sys.argv[1:4]
p = SlapPredictor.from_export(export)
mean, sigma = p.predict(np.load(images), ["turn on the stove", "wash the dishes"])
np.savez(out, mean=mean.numpy(), sigma=sigma.numpy())
code = predict_cli.main(["--export", export, "--image", sys.argv[4], "--out", sys.argv[5],
                         "--task", "turn on the stove", "--task", "wash the dishes"])
assert not [m for m in sys.modules if m.split(".")[0] in ("jax", "flax") and sys.modules[m]]
sys.exit(code)
"""


def test_predictor_and_predict_cli_run_without_jax(smoke_run, smoke_predictor, tmp_path):
    images = random_images(smoke_run, 2, seed=4)
    np.save(tmp_path / "images.npy", images)
    photo = np.random.default_rng(5).integers(0, 256, (60, 80, 3), dtype=np.uint8)
    Image.fromarray(photo).save(tmp_path / "photo.jpg")
    res = subprocess.run(
        [
            sys.executable, "-c", NO_JAX, str(smoke_run["export"]), str(tmp_path / "images.npy"),
            str(tmp_path / "out.npz"), str(tmp_path / "photo.jpg"), str(tmp_path / "plot.png"),
        ],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    got = np.load(tmp_path / "out.npz")
    mean, sigma = smoke_predictor.predict(images, ["turn on the stove", "wash the dishes"])
    np.testing.assert_allclose(got["mean"], mean.numpy(), atol=1e-6)
    np.testing.assert_allclose(got["sigma"], sigma.numpy(), atol=1e-6)
    assert "'turn on the stove': stand" in res.stdout and "sigma" in res.stdout
    with Image.open(tmp_path / "plot.png") as plot:
        assert plot.size[0] > 800 and plot.size[1] > 400


# =============================================================================
# Broken folders and failed exports
# =============================================================================


def broken_copy(smoke_run, tmp_path, name="broken"):
    folder = tmp_path / name
    shutil.copytree(smoke_run["export"], folder)
    return folder


def edit_json(folder, name, change):
    spec = json.loads((folder / name).read_text())
    change(spec)
    (folder / name).write_text(json.dumps(spec))
    writer.write_manifest(folder)  # the manifest agrees, so the deeper check must catch it


def expect_error(folder, pattern):
    with pytest.raises(tp.ExportError, match=pattern):
        tp.SlapPredictor.from_export(folder)


def test_broken_exports_name_the_bad_file(smoke_run, tmp_path):
    expect_error(tmp_path / "nowhere", "nowhere: export folder does not exist")

    folder = broken_copy(smoke_run, tmp_path, "no_head")
    (folder / "head.safetensors").unlink()
    expect_error(folder, r"head\.safetensors: missing")

    folder = broken_copy(smoke_run, tmp_path, "no_manifest")
    (folder / "manifest.json").unlink()
    expect_error(folder, r"manifest\.json: missing")

    folder = broken_copy(smoke_run, tmp_path, "truncated")
    path = folder / "clip" / "model.safetensors"
    path.write_bytes(path.read_bytes()[:1000])
    expect_error(folder, r"clip/model\.safetensors: corrupted or incomplete \(1000 bytes")

    folder = broken_copy(smoke_run, tmp_path, "flipped")
    path = folder / "head.safetensors"
    data = bytearray(path.read_bytes())
    data[-5] ^= 0xFF
    path.write_bytes(bytes(data))
    expect_error(folder, r"head\.safetensors: corrupted \(sha256")

    folder = broken_copy(smoke_run, tmp_path, "bad_json")
    (folder / "head.json").write_text("{not json")
    writer.write_manifest(folder)
    expect_error(folder, r"head\.json: not valid JSON")

    folder = broken_copy(smoke_run, tmp_path, "no_width")
    edit_json(folder, "head.json", lambda s: s.pop("width"))
    expect_error(folder, r"head\.json: missing field 'width'")

    folder = broken_copy(smoke_run, tmp_path, "wrong_size")
    edit_json(folder, "preprocess.json", lambda s: s.update(image_size=64))
    expect_error(folder, r"preprocess\.json: image_size 64 differs from 32")

    folder = broken_copy(smoke_run, tmp_path, "short_head")
    tensors = load_file(str(folder / "head.safetensors"))
    del tensors["norm_1.bias"]
    save_file(tensors, str(folder / "head.safetensors"))
    writer.write_manifest(folder)
    expect_error(
        folder, r"head\.safetensors: does not match head\.json \(missing \['norm_1.bias'\]"
    )

    folder = broken_copy(smoke_run, tmp_path, "bad_clip")
    edit_json(folder, "clip/config.json", lambda s: s["vision_config"].update(hidden_size=48))
    expect_error(folder, r"clip: transformers cannot load this CLIP")


def test_failed_export_leaves_no_folder_and_keeps_the_old_one(smoke_run, tmp_path, monkeypatch):
    def wrong(params, clip_config, head, images, tasks, modes=1):
        n, t, d = len(images), len(tasks), clip_config.projection_dim
        zeros = dict(e_v=(n, d), e_l=(t, d), mean=(n, t, 3), sigma=(n, t))
        return {k: np.zeros(shape, np.float32) for k, shape in zeros.items()}

    # The torch-vs-JAX check runs on the finished temporary folder, just before the rename.
    monkeypatch.setattr(writer, "jax_predictions", wrong)
    with pytest.raises(tp.ExportError, match="disagrees with JAX beyond 0.0001: e_v max"):
        writer.export_run(smoke_run["workdir"], tmp_path / "new")
    assert list(tmp_path.iterdir()) == []
    old = broken_copy(smoke_run, tmp_path, "old")
    before = (old / "manifest.json").read_bytes()
    with pytest.raises(tp.ExportError, match="disagrees with JAX"):
        writer.export_run(smoke_run["workdir"], old)
    assert [p.name for p in tmp_path.iterdir()] == ["old"]
    assert (old / "manifest.json").read_bytes() == before
    tp.check_export(old)


def test_export_refuses_bad_targets_and_steps(smoke_run, tmp_path, capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("not an export")
    with pytest.raises(writer.ExportError, match="not an export folder; refusing"):
        writer.export_run(smoke_run["workdir"], mine, check=False)
    assert (mine / "notes.txt").exists()
    code = export_cli.main(["--workdir", str(smoke_run["workdir"]), "--out", str(tmp_path / "x"),
                            "--step", "7"])  # fmt: skip
    assert code == 2 and "no step 7 (have 1)" in capsys.readouterr().err
    assert export_cli.main(["--workdir", str(tmp_path), "--out", str(tmp_path / "x")]) == 2
    assert "not a training run" in capsys.readouterr().err
