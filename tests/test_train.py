"""The trainer: loss goes down, resume is exact, data parallelism is exact, freezing holds."""

import json
import os
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest
import run_fixture
from tolerances import FORWARD, assert_close

from slapjax import checkpoints, model, train, train_step
from slapjax import clip as clip_lib
from slapjax import config as cfg

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.slow
def test_loss_goes_down_and_outputs_are_written(tfds_dir, tmp_path):
    config = run_fixture.smoke_config(tfds_dir, "train.epochs=20", "train.checkpoint_every=30")
    final = train.train_and_evaluate(config, str(tmp_path), progress=False)
    curve = run_fixture.losses(tmp_path)
    assert len(curve) == final["step"] == 20 * 5  # 44 training images // 8
    # The fixture's frames are flat colours with random poses, so little is
    # learnable beyond the targets' spread; tests/test_smoke.py checks learning
    # on the synthetic kitchens.
    assert np.mean(curve[-10:]) < 0.9 * np.mean(curve[:5])
    assert os.path.exists(tmp_path / "tensorboard")
    steps = sorted(int(s) for s in os.listdir(tmp_path / "checkpoints") if s.isdigit())
    assert steps[-1] == 100 and len(steps) <= config.train.keep_checkpoints
    assert np.isfinite(final["eval/unseen_dF"]) and final["eval/unseen_pairs"] > 0
    # The norms are logged; param_norm (computed at log time, outside the step) is that of
    # the final parameters.
    last = [r for r in run_fixture.metrics(tmp_path) if "loss" in r][-1]
    _, _, params = checkpoints.load_params(str(tmp_path))
    mask = train_step.trainable_mask(params, train_step.effective_rules(config))
    trained = [v for k, v in train_step.flatten(params).items() if mask[k]]
    assert last["grad_norm"] > 0
    expected = np.sqrt(sum(float(np.sum(np.square(np.asarray(v, np.float64)))) for v in trained))
    np.testing.assert_allclose(last["param_norm"], expected, rtol=1e-5)


def test_resuming_a_mismatched_checkpoint_says_which_and_why(tfds_dir, tmp_path):
    config = run_fixture.smoke_config(tfds_dir, "train.epochs=1", "train.checkpoint_every=2")
    train.train_and_evaluate(config, str(tmp_path), stop_after=2, progress=False)
    other = run_fixture.smoke_config(tfds_dir, "train.epochs=1", "model.head_depth=3")
    # Refused by the run folder's config, before any restore...
    with pytest.raises(train.TrainingError, match=r"model\.head_depth 4 -> 3"):
        train.train_and_evaluate(other, str(tmp_path), progress=False)
    # ...and, when config.json agrees (a step an older slapjax wrote), by the restore itself.
    (tmp_path / "config.json").write_text(json.dumps(other.to_dict()))
    with pytest.raises(train.TrainingError, match=r"checkpoints/2: cannot resume"):
        train.train_and_evaluate(other, str(tmp_path), progress=False)


@pytest.mark.parametrize("cache", ["none", "host", "device", "frozen"])
def test_resume_matches_an_uninterrupted_run(tfds_dir, tmp_path, cache):
    # none: grain's iterator state; host and device: the decoded cache's (epoch, position);
    # frozen: E_V frozen, batches of cached image embeddings (a HostCache of them).
    which = ["model.train_vision=false"] if cache == "frozen" else [f"data.cache={cache}"]
    config = run_fixture.smoke_config(
        tfds_dir, "train.epochs=2", "train.checkpoint_every=5", *which
    )
    train.train_and_evaluate(config, str(tmp_path / "whole"), progress=False)
    # "Killed" after 7 steps: the last checkpoint is step 5, so 2 steps are redone.
    train.train_and_evaluate(config, str(tmp_path / "split"), stop_after=7, progress=False)
    for s in os.listdir(tmp_path / "split" / "checkpoints"):
        if s.isdigit() and int(s) > 5:
            shutil.rmtree(tmp_path / "split" / "checkpoints" / s)
    train.train_and_evaluate(config, str(tmp_path / "split"), progress=False)
    _, _, whole = checkpoints.load_params(str(tmp_path / "whole"))
    _, _, split = checkpoints.load_params(str(tmp_path / "split"))
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(split), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)


def test_frozen_parts_stay_bit_identical(tfds_dir, tmp_path):
    config = run_fixture.smoke_config(tfds_dir, "train.epochs=1")
    clip_config, init = train_step.init_clip(
        config, jax.random.fold_in(jax.random.key(config.seed), 1)
    )
    train.train_and_evaluate(config, str(tmp_path / "ev"), progress=False)
    _, _, params = checkpoints.load_params(str(tmp_path / "ev"))
    for key in ("text_model", "text_projection", "logit_scale"):
        for a, b in zip(
            jax.tree.leaves(init[key]), jax.tree.leaves(params["clip"][key]), strict=True
        ):
            np.testing.assert_array_equal(a, b)
    # E_V trained: it moved.
    moved = [
        np.abs(a - b).max()
        for a, b in zip(
            jax.tree.leaves(init["vision_model"]),
            jax.tree.leaves(params["clip"]["vision_model"]),
            strict=True,
        )
    ]
    assert max(moved) > 0
    # E_V frozen (cached image embeddings): the whole CLIP stays put.
    frozen = run_fixture.smoke_config(tfds_dir, "train.epochs=1", "model.train_vision=false")
    train.train_and_evaluate(frozen, str(tmp_path / "frozen"), progress=False)
    _, _, params = checkpoints.load_params(str(tmp_path / "frozen"))
    for a, b in zip(jax.tree.leaves(init), jax.tree.leaves(params["clip"]), strict=True):
        np.testing.assert_array_equal(a, b)


def test_every_parameter_needs_a_rule():
    params = {"clip": {"vision_model": {"w": np.zeros(2)}, "extra": {"w": np.zeros(2)}}}
    with pytest.raises(
        train.TrainingError, match="1 parameters match no freeze rule.*clip/extra/w"
    ):
        train_step.trainable_mask(params, (("clip/vision_model/.*", "train"),))
    mask = train_step.trainable_mask(params, (("clip/extra/.*", "frozen"), ("clip/.*", "train")))
    assert mask == {"clip/vision_model/w": True, "clip/extra/w": False}


def test_base_head_has_about_a_million_parameters():
    config = cfg.load_experiment("base")
    head = model.head_from_config(config)
    dim = clip_lib.preset(config.clip.preset).projection_dim
    x = np.zeros((1, dim), np.float32)
    n = model.count_params(head.init(jax.random.key(0), x, x[:, None])["params"])
    assert 0.9e6 <= n <= 1.2e6, n


def test_text_tower_is_not_in_the_step(tfds_dir, monkeypatch):
    config = run_fixture.smoke_config(tfds_dir)
    clip_config, clip_params = train_step.init_clip(config, jax.random.key(0))
    calls = []
    real = clip_lib.encode_text
    monkeypatch.setattr(clip_lib, "encode_text", lambda *a, **k: calls.append(1) or real(*a, **k))
    head = model.head_from_config(config)
    # Positive control: building the cache does run the text tower (a fresh one: the
    # jitted tower is cached per CLIP config, and an earlier test may have traced it).
    from slapjax import text_cache

    text_cache.text_tower.cache_clear()
    cache = text_cache.build(
        clip_params, clip_config, [{"description": "wash", "rephrasings": []}], progress=False
    )
    assert calls
    calls.clear()
    x = np.zeros((1, clip_config.projection_dim), np.float32)
    params = {"clip": clip_params, "head": head.init(jax.random.key(1), x, x[:, None])["params"]}
    mask = train_step.trainable_mask(params, train_step.effective_rules(config))
    tp, fp = train_step.split_params(params, mask)
    opt = train_step.make_optimizer(config, 10, mask, params)
    tables = train_step.TextTables(cache.embeddings, cache.task_strings, cache.task_num_strings)
    state = train_step.TrainState(np.zeros((), np.int32), tp, fp, opt.init(tp), tables)
    size = clip_config.vision.image_size
    batch = {
        "image": np.zeros((2, size, size, 3), np.uint8),
        "target_mean": np.zeros((2, 1, 3), np.float32),
        "target_sigma": np.ones((2, 1), np.float32),
        "task_index": np.zeros((2, 1), np.int32),
        "pair_mask": np.ones((2, 1), bool),
    }
    update = jax.jit(
        train_step.make_update(clip_config, head, opt, rephrase=True, cached_images=False)
    )
    hlo = update.lower(state, batch, jax.random.key(0)).as_text()
    assert not calls
    # The text tower's weights pass through the step (they sit in the frozen
    # state) but no operation reads the token embedding table.
    table = f"tensor<{clip_config.text.vocab_size}x{clip_config.text.hidden_size}xf32>"
    lines = [line for line in hlo.splitlines() if table in line]
    assert any("func.func public @main" in line for line in lines)
    assert not [line for line in lines if "stablehlo." in line]


def test_non_finite_loss_names_the_step(tfds_dir, tmp_path, monkeypatch):
    real = train_step.device_batch
    count = {"n": 0}

    def poisoned(batch, **kw):
        out = real(batch, **kw)
        count["n"] += 1
        if count["n"] == 3:
            out["target_mean"] = np.full_like(out["target_mean"], np.nan)
        return out

    monkeypatch.setattr(train, "device_batch", poisoned)
    config = run_fixture.smoke_config(tfds_dir, "train.epochs=1", "train.log_every=5")
    with pytest.raises(train.TrainingError, match="non-finite loss nan at step 3"):
        train.train_and_evaluate(config, str(tmp_path), progress=False)


DP_SCRIPT = """
import json, sys
import jax
from slapjax import config as cfg, train
config = cfg.load_experiment("smoke", None, ["data.dir=" + sys.argv[1], "train.batch_size=8",
                                             "train.log_every=1", "train.epochs=1"])
train.train_and_evaluate(config, sys.argv[2], progress=False)
print(jax.device_count())
"""


@pytest.mark.slow
def test_eight_fake_devices_give_the_same_losses(tfds_dir, tmp_path):
    out = {}
    for n in (1, 8):
        env = dict(
            os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n}", JAX_PLATFORMS="cpu"
        )
        res = subprocess.run(
            [sys.executable, "-c", DP_SCRIPT, tfds_dir, str(tmp_path / str(n))],
            env=env,
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=300,
        )
        assert res.returncode == 0, res.stderr[-2000:]
        assert res.stdout.strip().splitlines()[-1] == str(n)
        out[n] = run_fixture.losses(tmp_path / str(n))
    assert len(out[1]) == 5
    assert_close(out[8], out[1], ulps=FORWARD)  # 8 devices, 1 device: two programs


def test_base_without_data_or_clip_stops_at_once_saying_what_is_missing(capsys, tmp_path):
    assert train.main(["--exp", "base", "--workdir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "config.data.dir is empty" in err and "python -m data_pipeline build" in err
    assert (
        train.main(["--exp", "base", "--arg", f"data={tmp_path}", "--workdir", str(tmp_path)]) == 2
    )
    err = capsys.readouterr().err
    assert "config.clip.init is empty" in err and "--arg clip=PATH" in err
    assert not os.path.exists(tmp_path / "checkpoints")


def test_init_from_a_clip_checkpoint_then_finetune_from_the_run(tfds_dir, tmp_path):
    # A CLIP checkpoint on disk, loaded through the same path as a real one.
    clip_config = clip_lib.preset("tiny")
    clip_params = jax.tree.map(np.asarray, clip_lib.init_params(clip_config, jax.random.key(7)))
    clip_lib.save_hf(clip_config, clip_params, tmp_path / "clip")
    config = run_fixture.smoke_config(tfds_dir, "train.epochs=1", f"clip.init={tmp_path / 'clip'}")
    train.train_and_evaluate(config, str(tmp_path / "base"), progress=False)
    _, _, base = checkpoints.load_params(str(tmp_path / "base"))
    for a, b in zip(
        jax.tree.leaves(clip_params["text_model"]),
        jax.tree.leaves(base["clip"]["text_model"]),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
    # Head-only fine-tuning on one take starts from every parameter of that run.
    take = "uniB_cook_4_1"
    ft = cfg.load_experiment(
        "finetune_head",
        f"parent=smoke,from={tmp_path / 'base'},take={take}",
        [f"data.dir={tfds_dir}", "train.epochs=2", "train.batch_size=4"],
    )
    train.train_and_evaluate(ft, str(tmp_path / "ft"), progress=False)
    _, _, tuned = checkpoints.load_params(str(tmp_path / "ft"))
    for a, b in zip(jax.tree.leaves(base["clip"]), jax.tree.leaves(tuned["clip"]), strict=True):
        np.testing.assert_array_equal(a, b)
    assert (
        max(
            np.abs(a - b).max()
            for a, b in zip(
                jax.tree.leaves(base["head"]), jax.tree.leaves(tuned["head"]), strict=True
            )
        )
        > 0
    )


@pytest.mark.slow
def test_bfloat16_trains_like_float32_with_float32_parameters(tfds_dir, tmp_path):
    # 200 steps of the tiny recipe from the same seed; the final loss is the mean of the
    # last 20 logged steps (single steps are noisy: each batch holds a few images).
    common = ("train.epochs=1000", "train.checkpoint_every=1000", "train.eval_every=0")
    final = {}
    for dtype in ("float32", "bfloat16"):
        config = run_fixture.smoke_config(tfds_dir, *common, f"model.dtype={dtype}")
        workdir = str(tmp_path / dtype)
        train.train_and_evaluate(config, workdir, stop_after=200, progress=False)
        run_losses = run_fixture.losses(workdir)
        assert len(run_losses) == 200
        final[dtype] = float(np.mean(run_losses[-20:]))
        _, _, params = checkpoints.load_params(workdir)
        assert {np.asarray(p).dtype for p in jax.tree.leaves(params)} == {np.dtype("float32")}
    assert final["bfloat16"] == pytest.approx(final["float32"], rel=0.05), final


@pytest.mark.parametrize("process", [0, 1])
def test_the_cli_joins_the_job_before_the_experiment_prepares_its_data(
    monkeypatch, tmp_path, process
):
    # An experiment's `prepare` (smoke's makes its dataset) may use JAX, after which
    # jax.distributed can no longer be joined; in a job only process 0 prepares, the others
    # wait for it at a barrier.
    import experiments.smoke as smoke

    calls = []
    monkeypatch.setattr(train, "maybe_initialize_distributed", lambda: calls.append("join"))
    monkeypatch.setattr(smoke, "prepare", lambda config: calls.append("prepare"))
    monkeypatch.setattr(train.jax, "process_index", lambda: process)
    monkeypatch.setattr(train.jax, "process_count", lambda: 2)
    monkeypatch.setattr(
        train.multihost_utils, "sync_global_devices", lambda name: calls.append("wait")
    )
    monkeypatch.setattr(train, "train_and_evaluate", lambda c, w: calls.append("train") or {})
    assert train.main(["--exp", "smoke", "--workdir", str(tmp_path / "run")]) == 0
    assert calls == (["join", "prepare", "wait", "train"] if process == 0 else
                     ["join", "wait", "train"])  # fmt: skip
