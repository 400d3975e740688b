"""Pretrains a small CLIP contrastively on the synthetic kitchens' frames and captions.

    python -m slapjax.clip_pretrain --data ROOT --out WORKDIR [--exp clip_synthetic] \
        [--arg runlocal]
        [--set train.steps=600 ...]

ROOT is a synthetic dataset (`python -m data_pipeline synth --out ROOT`); the
kitchens are rebuilt from its ground-truth file and views are rendered and
captioned directly (`slapjax.sim.views`), so no video is decoded.
WORKDIR gets:

  config.json      the experiment config
  metrics.jsonl    one line per logged step: step, loss, i2t/t2i accuracy, temperature
  clip/            the model, `slapjax.clip.save_hf` (a transformers CLIPModel folder)
  retrieval.json   zero-shot caption retrieval on held-out views, before and after training

Retrieval: every held-out view's canonical caption goes into a pool of
distinct captions; each view ranks the pool by cosine similarity; top-k is the
share of views whose own caption is among the k best. Chance is k / pool size.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from slapjax import clip, files
from slapjax import config as config_lib
from slapjax.sim import ground_truth, views

# ---------------------------------------------------------------------------
# Model.
# ---------------------------------------------------------------------------


def clip_config(model, image_size: int) -> clip.ClipConfig:
    """CLIP's architecture at the config's widths (the real vocabulary, 77-token context)."""
    if image_size % model.patch_size:
        raise ValueError(
            f"image size {image_size} is not a multiple of model.patch_size {model.patch_size}"
        )
    base = clip.preset("tiny")
    w = model.width
    vision = base.vision.__class__(
        hidden_size=w,
        intermediate_size=4 * w,
        num_hidden_layers=model.vision_layers,
        num_attention_heads=model.heads,
        image_size=image_size,
        patch_size=model.patch_size,
    )
    text = base.text.__class__(
        hidden_size=w,
        intermediate_size=4 * w,
        num_hidden_layers=model.text_layers,
        num_attention_heads=model.heads,
    )
    cfg = base.replace(vision=vision, text=text, projection_dim=model.projection_dim)
    cfg.validate()
    return cfg


# ---------------------------------------------------------------------------
# Data.
# ---------------------------------------------------------------------------


def make_views(root, data, seed: int):
    """Renders and captions training and held-out views of every kitchen in `root`."""
    truth = ground_truth.load(root)
    gt, kitchens = truth.raw, truth.kitchens
    size = data.image_size or int(gt["image_size"])
    train, held = {"images": [], "wordings": []}, {"images": [], "captions": []}
    for i, (_, kitchen) in enumerate(
        tqdm(sorted(kitchens.items()), desc="rendering CLIP views", unit="kitchen")
    ):
        rng = np.random.default_rng([seed, i, 1])
        imgs, canon, words = views.captioned_views(
            kitchen,
            data.frames_per_kitchen,
            size,
            rng,
            variants=data.caption_variants,
            station_fraction=data.station_fraction,
        )
        train["images"].append(imgs)
        train["wordings"] += [[c] + w for c, w in zip(canon, words, strict=True)]
        rng = np.random.default_rng([seed, i, 2])
        imgs, canon, _ = views.captioned_views(
            kitchen, data.heldout_per_kitchen, size, rng, station_fraction=data.station_fraction
        )
        held["images"].append(imgs)
        held["captions"] += canon
    train["images"] = np.concatenate(train["images"])
    held["images"] = np.concatenate(held["images"])
    return size, train, held


def tokenize_all(texts):
    """Token ids [N, L] with L the longest caption (rounded up to 8); the causal text tower
    pooled at the end-of-text token gives the same embedding as with 77 columns."""
    ids = clip.tokenize(list(texts))
    length = int((ids != 0).sum(1).max())
    length = min(clip.CONTEXT_LENGTH, -(-length // 8) * 8)
    return ids[:, :length]


# ---------------------------------------------------------------------------
# Evaluation.
# ---------------------------------------------------------------------------


def retrieval(params, cfg, images, captions, batch: int = 128) -> dict:
    """Zero-shot caption retrieval (see the module docstring)."""
    pool = sorted(set(captions))
    target = np.array([pool.index(c) for c in captions])
    enc_i = jax.jit(lambda p, x: clip.encode_image(p, cfg, x))
    enc_t = jax.jit(lambda p, t: clip.encode_text(p, cfg, t))
    ei = np.concatenate(
        [
            np.asarray(
                enc_i(params, clip.preprocess_images(images[i : i + batch], cfg.vision.image_size))
            )
            for i in range(0, len(images), batch)
        ]
    )
    ids = tokenize_all(pool)
    et = np.concatenate(
        [np.asarray(enc_t(params, ids[i : i + batch])) for i in range(0, len(ids), batch)]
    )
    ei /= np.linalg.norm(ei, axis=1, keepdims=True)
    et /= np.linalg.norm(et, axis=1, keepdims=True)
    sim = ei @ et.T
    rank = (sim > sim[np.arange(len(sim)), target][:, None]).sum(1)  # 0 = best
    k5 = min(5, len(pool))
    return {
        "top1": float((rank < 1).mean()),
        "top5": float((rank < k5).mean()),
        "chance_top1": 1.0 / len(pool),
        "chance_top5": k5 / len(pool),
        "views": len(captions),
        "captions": len(pool),
    }


# ---------------------------------------------------------------------------
# Training.
# ---------------------------------------------------------------------------


def pretrain(config, data_root, workdir) -> dict:
    """Renders views, trains, saves WORKDIR/clip and WORKDIR/retrieval.json.

    Returns the retrieval dict (what retrieval.json holds).
    """
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / "config.json").write_text(json.dumps(config_lib.to_dict(config), indent=1))
    t0 = time.time()
    size, train, held = make_views(data_root, config.data, config.seed)
    cfg = clip_config(config.model, size)
    t_views = time.time() - t0

    tc = config.train
    schedule = optax.warmup_cosine_decay_schedule(
        0.0, tc.lr, max(tc.warmup_steps, 1), max(tc.steps, 2), tc.lr * 0.05
    )
    optimizer = optax.adamw(schedule, weight_decay=tc.weight_decay)
    key = jax.random.key(config.seed)
    state = clip.init_train_state(cfg, optimizer, key)
    before = retrieval(state.params, cfg, held["images"], held["captions"])
    step_fn = clip.make_train_step(cfg, optimizer)

    wordings = train["wordings"]
    ids_all = tokenize_all([w for ws in wordings for w in ws])
    per = len(wordings[0])
    n = len(train["images"])
    if n < tc.batch_size:
        raise ValueError(f"{n} training views is fewer than train.batch_size {tc.batch_size}")
    rng = np.random.default_rng(config.seed)
    order, pos = rng.permutation(n), 0
    losses = []
    metrics_path = workdir / "metrics.jsonl"
    with open(metrics_path, "w") as log:
        for step in tqdm(range(tc.steps), desc="CLIP pretraining", unit="step"):
            if pos + tc.batch_size > n:
                order, pos = rng.permutation(n), 0
            idx = order[pos : pos + tc.batch_size]
            pos += tc.batch_size
            # One of each view's wordings per step (the canonical one among them).
            which = rng.integers(0, per, len(idx))
            batch = {
                "pixels": jnp.asarray(clip.preprocess_images(train["images"][idx], size)),
                "token_ids": jnp.asarray(ids_all[idx * per + which]),
            }
            state, m = step_fn(state, batch)
            loss = float(m["loss"])
            if not np.isfinite(loss):
                raise FloatingPointError(f"non-finite CLIP loss {loss} at step {step}")
            losses.append(loss)
            if step % tc.log_every == 0 or step == tc.steps - 1:
                log.write(json.dumps({"step": step, **{k: float(v) for k, v in m.items()}}) + "\n")
                log.flush()
    t_train = time.time() - t0 - t_views

    clip.save_hf(cfg, jax.device_get(state.params), workdir / "clip")
    after = retrieval(state.params, cfg, held["images"], held["captions"])
    k = max(1, min(20, len(losses) // 5))
    result = {
        **after,
        "before_training": before,
        "steps": tc.steps,
        "batch_size": tc.batch_size,
        "train_views": n,
        "image_size": size,
        "params": clip.count_params(state.params),
        "loss_first": float(np.mean(losses[:k])),
        "loss_last": float(np.mean(losses[-k:])),
        "seconds_rendering": round(t_views, 1),
        "seconds_training": round(t_train, 1),
    }
    files.atomic_write_json(workdir / "retrieval.json", result, indent=1)
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m slapjax.clip_pretrain", description=__doc__.split("\n")[0]
    )
    p.add_argument(
        "--data", required=True, help="synthetic dataset root (has synth_ground_truth.json)"
    )
    p.add_argument("--out", required=True, help="workdir")
    p.add_argument("--exp", default="clip_synthetic")
    p.add_argument("--arg", default=None, help="experiment switches, e.g. runlocal")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    args = p.parse_args(argv)
    try:
        config = config_lib.load_experiment(
            args.exp, args.arg, [f"data.root={args.data}", *args.set]
        )
        result = pretrain(config, args.data, args.out)
    except (config_lib.ConfigError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(
        f"caption retrieval on {result['views']} held-out views ({result['captions']} captions): "
        f"top-1 {result['top1']:.3f} (chance {result['chance_top1']:.3f}), "
        f"top-5 {result['top5']:.3f} (chance {result['chance_top5']:.3f}); "
        f"before training {result['before_training']['top1']:.3f} / "
        f"{result['before_training']['top5']:.3f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
