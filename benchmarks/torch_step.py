"""The same SLAP train step in PyTorch, timed against the JAX step on the same batch.

    .venv/bin/python -m benchmarks.torch_step [--recipe vit_b32 synthetic] [--batch 8]
        [--repeats 3]

PyTorch model: transformers' `CLIPVisionModelWithProjection` (E_V, loaded with the JAX
weights through `slapjax.clip.hf_state_dict`) + the same head (split first layer, LayerNorm
eps 1e-6, tanh-GELU, softplus sigma + sigma_min) + the same Fréchet loss averaged over valid
pairs + `torch.optim.AdamW` with the trainer's parameter groups (CLIP at `vision_lr_mult`,
weight decay on matrices only) and global-norm clipping. Both sides start from the same
weights, preprocess the same uint8 images inside the step, gather the description's text
embedding per pair (no rephrasing, so both see the same text) and run float32. PyTorch gets
as many threads as the machine has cores, which is what XLA's CPU client uses.

Checked before timing: the losses of the first two steps agree (the second after one AdamW
update, with a constant learning rate). The two steps are timed round-robin so that load on
a shared machine hits both alike; the figure is JAX time / PyTorch time (below 1: JAX faster).
"""

from __future__ import annotations

import argparse
import os

import jax
import numpy as np

from benchmarks import common
from benchmarks import train_step as ts


def _torch_model(setup: ts.Setup):
    import torch
    import transformers
    from torch import nn

    from slapjax import clip as clip_lib

    hf = setup.clip_config.to_hf()
    vision_config = transformers.CLIPVisionConfig(
        **{**hf["vision_config"], "projection_dim": hf["projection_dim"]}
    )
    tower = transformers.CLIPVisionModelWithProjection(vision_config)
    state = clip_lib.hf_state_dict(setup.clip_config, setup.params["clip"])
    vision_state = {
        k: torch.from_numpy(v)
        for k, v in state.items()
        if k.startswith(("vision_model.", "visual_projection."))
    }
    missing, unexpected = tower.load_state_dict(vision_state, strict=False)
    missing = [k for k in missing if not k.endswith("position_ids")]
    if missing or unexpected:
        raise RuntimeError(f"torch vision tower: missing {missing}, unexpected {unexpected}")

    head_cfg = setup.head
    dim, width = setup.clip_config.projection_dim, head_cfg.width

    class Head(nn.Module):
        def __init__(self):
            super().__init__()
            self.in_image = nn.Linear(dim, width)
            self.in_text = nn.Linear(dim, width, bias=False)
            self.norms = nn.ModuleList(
                [nn.LayerNorm(width, eps=1e-6) for _ in range(head_cfg.depth - 1)]
            )
            self.dense = nn.ModuleList([nn.Linear(width, width) for _ in range(head_cfg.depth - 2)])
            self.out = nn.Linear(width, 4)

        def forward(self, e_v, e_l):
            h = self.in_image(e_v)[:, None, :] + self.in_text(e_l)
            h = nn.functional.gelu(self.norms[0](h), approximate="tanh")
            for dense, norm in zip(self.dense, self.norms[1:], strict=True):
                h = nn.functional.gelu(norm(dense(h)), approximate="tanh")
            out = self.out(h)
            sigma = nn.functional.softplus(out[..., 3]) + head_cfg.sigma_min
            return out[..., :3], sigma

    head = Head()
    p = setup.params["head"]
    with torch.no_grad():

        def dense(mod, name):
            mod.weight.copy_(torch.from_numpy(np.asarray(p[name]["kernel"]).T.copy()))
            if "bias" in p[name]:
                mod.bias.copy_(torch.from_numpy(np.array(p[name]["bias"])))

        dense(head.in_image, "in_image")
        dense(head.in_text, "in_text")
        for i, mod in enumerate(head.dense, start=1):
            dense(mod, f"dense_{i}")
        dense(head.out, "out")
        for i, norm in enumerate(head.norms):
            norm.weight.copy_(torch.from_numpy(np.array(p[f"norm_{i}"]["scale"])))
            norm.bias.copy_(torch.from_numpy(np.array(p[f"norm_{i}"]["bias"])))
    return tower, head


def make_torch_step(setup: ts.Setup, *, fused: bool = False):
    """(step(batch) -> loss float, the two modules, phases).

    fused: `torch.optim.AdamW(fused=True)` (one kernel over all parameters) instead of the
    default multi-tensor ("foreach") implementation. `phases` holds `forward(batch)` (the
    loss, autograd recording) and `forward_backward(batch)` (loss and gradients, no update).
    """
    import torch

    from slapjax import model as model_lib

    tower, head = _torch_model(setup)
    o = setup.config.optim
    groups = []
    for mult, mod in ((o.vision_lr_mult, tower), (1.0, head)):
        named = list(mod.named_parameters())
        groups.append(
            {
                "params": [q for _, q in named if q.ndim >= 2],
                "lr": o.lr * mult,
                "weight_decay": o.weight_decay,
            }
        )
        groups.append(
            {"params": [q for _, q in named if q.ndim < 2], "lr": o.lr * mult, "weight_decay": 0.0}
        )
    optimizer = torch.optim.AdamW(groups, betas=(o.b1, o.b2), eps=1e-8, fused=fused)
    params = [q for g in groups for q in g["params"]]
    mean = torch.tensor(model_lib.CLIP_MEAN, dtype=torch.float32)
    std = torch.tensor(model_lib.CLIP_STD, dtype=torch.float32)
    text = torch.from_numpy(np.asarray(setup.text.embeddings))
    first_string = torch.from_numpy(np.asarray(setup.text.task_strings)[:, 0].astype(np.int64))

    def frechet(mu1, s1, mu2, s2):
        d2 = ((mu1 - mu2) ** 2).sum(-1) + 2.0 * (s1 - s2) ** 2
        positive = ~(d2 <= 1e-18)
        return torch.where(positive, torch.sqrt(torch.where(positive, d2, 1.0)), 0.0)

    def forward(batch):
        x = batch["image"].float() / 255.0
        x = ((x - mean) / std).permute(0, 3, 1, 2)
        e_v = tower(pixel_values=x).image_embeds
        e_v = e_v / (e_v.norm(dim=-1, keepdim=True) + 1e-6)
        e_l = text[first_string[batch["task_index"]]]
        mu, sigma = head(e_v, e_l)
        d = frechet(mu, sigma, batch["target_mean"], batch["target_sigma"])
        m = batch["pair_mask"].float()
        return (d * m).sum() / m.sum().clamp(min=1.0)

    def forward_backward(batch):
        loss = forward(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        return loss

    def step(batch):
        loss = forward_backward(batch)
        if o.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, o.grad_clip)
        optimizer.step()
        return float(loss.detach())

    return step, tower, head, {"forward": forward, "forward_backward": forward_backward}


def torch_batch(batch: dict) -> dict:
    import torch

    out = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}
    out["task_index"] = out["task_index"].long()
    return out


def run(
    setup: ts.Setup,
    grouped: dict,
    *,
    repeats: int = 3,
    jax_step: ts.StepFn | None = None,
    phases: bool = True,
) -> dict:
    """JAX against PyTorch on `grouped`; `jax_step` must use rephrase=False (built if None).

    PyTorch runs twice: with the default AdamW (multi-tensor "foreach") and with
    `fused=True`; the figure is against the faster. With `phases`, the forward pass (autograd
    recording in PyTorch) and forward + backward are timed alone on both sides too, so the
    step splits into forward, backward and optimizer.
    """
    import torch

    from slapjax import train_step

    threads = os.cpu_count()
    torch.set_num_threads(threads)
    jax_step = jax_step or ts.StepFn(setup, rephrase=False)
    # Fresh JAX state, the same initial weights as the PyTorch model.
    jax_step_parity = ts.StepFn(setup, rephrase=False)
    jax_step_parity.executables = jax_step.executables
    device_batch = jax_step_parity.shard(grouped)
    jax_losses = [float(jax_step_parity.run_compiled(device_batch)["loss"]) for _ in range(2)]
    del jax_step_parity
    step, tower, _, torch_phases = make_torch_step(setup)
    fused_step, *_ = make_torch_step(setup, fused=True)
    tb = torch_batch(grouped)
    torch_losses = [step(tb) for _ in range(2)]
    fused_losses = [fused_step(tb) for _ in range(2)]

    fns = {
        "jax": ts.step_runner(jax_step, grouped),
        "torch": lambda: step(tb),
        "torch_fused": lambda: fused_step(tb),
    }
    if phases:
        loss_fn = train_step.make_loss(
            setup.clip_config, setup.head, rephrase=False, cached_images=False
        )
        state = ts.StepFn(setup, rephrase=False).state
        rng = jax.random.key(0)
        forward = jax.jit(loss_fn)
        forward_backward = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))
        fns["jax_forward"] = lambda: jax.block_until_ready(
            forward(state.params, state, device_batch, rng)
        )
        fns["jax_forward_backward"] = lambda: jax.block_until_ready(
            forward_backward(state.params, state, device_batch, rng)
        )
        fns["torch_forward"] = lambda: float(torch_phases["forward"](tb).detach())
        fns["torch_forward_backward"] = lambda: float(torch_phases["forward_backward"](tb).detach())
        for k in ("jax_forward", "jax_forward_backward", "torch_forward", "torch_forward_backward"):
            fns[k]()  # compile / warm up
    times = ts.interleaved_times(fns, repeats)
    return {
        "recipe": setup.recipe,
        "batch": int(grouped["image"].shape[0]),
        "repeats": repeats,
        "torch_threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "torch_attention": tower.config._attn_implementation,
        "jax_devices": f"{jax.device_count()} x {jax.devices()[0].platform}",
        "jax_losses": jax_losses,
        "torch_losses": torch_losses,
        "torch_fused_losses": fused_losses,
        "jax_s": times["jax"],
        "torch_s": times["torch"],
        "torch_fused_s": times["torch_fused"],
        "torch_best_s": min(times["torch"], times["torch_fused"]),
        "phases": {k: v for k, v in times.items() if k.endswith(("forward", "backward"))},
    }


def split(r: dict, side: str, step_s: float) -> dict | None:
    """Seconds of forward, backward (forward+backward minus forward) and the optimizer."""
    p = r.get("phases") or {}
    if f"{side}_forward" not in p:
        return None
    fwd, fwd_bwd = p[f"{side}_forward"], p[f"{side}_forward_backward"]
    return {"forward": fwd, "backward": fwd_bwd - fwd, "optimizer": step_s - fwd_bwd}


def report(r: dict) -> list[str]:
    lines = [
        f"{r['recipe']}: JAX vs PyTorch {r['torch_version']} ({r['torch_threads']} threads, "
        f"{r['torch_attention']} attention), batch {r['batch']}, fastest of {r['repeats']}",
        f"  losses step 1, 2: JAX {r['jax_losses'][0]:.6f}, {r['jax_losses'][1]:.6f}; "
        f"PyTorch {r['torch_losses'][0]:.6f}, {r['torch_losses'][1]:.6f} "
        f"(fused AdamW {r['torch_fused_losses'][0]:.6f}, {r['torch_fused_losses'][1]:.6f})",
        f"  step: JAX {r['jax_s'] * 1e3:.1f} ms, PyTorch {r['torch_s'] * 1e3:.1f} ms "
        f"(fused AdamW {r['torch_fused_s'] * 1e3:.1f} ms): "
        f"JAX/PyTorch {r['jax_s'] / r['torch_best_s']:.2f} against the faster",
    ]
    jax_split = split(r, "jax", r["jax_s"])
    torch_split = split(r, "torch", r["torch_s"])  # the phases ran on the default-AdamW model
    if jax_split and torch_split:
        for k in jax_split:
            lines.append(
                f"  {k:10s} JAX {jax_split[k] * 1e3:8.1f} ms  "
                f"PyTorch {torch_split[k] * 1e3:8.1f} ms"
                f"  ratio {jax_split[k] / max(torch_split[k], 1e-9):.2f}"
            )
    return lines


def run_recipes(recipes=("vit_b32", "synthetic"), *, batch=None, repeats=3, phases=True):
    """{"recipes": [run(...) for each recipe]}: the form `benchmarks.run_all` reports."""
    results = []
    for recipe in recipes:
        setup = ts.make_setup(recipe)
        grouped, _ = ts.make_batches(setup, batch or ts.DEFAULT_BATCH[recipe])
        results.append(run(setup, grouped, repeats=repeats, phases=phases))
        print("\n".join(report(results[-1])), flush=True)
    return {"recipes": results}


def markdown(result: dict) -> str:
    return common.code_block(line for r in result["recipes"] for line in report(r))


def figures(result: dict) -> dict:
    out = {}
    for r in result["recipes"]:
        out[f"{r['recipe']}: JAX step s"] = r["jax_s"]
        out[f"{r['recipe']}: PyTorch step s (foreach)"] = r["torch_s"]
        out[f"{r['recipe']}: PyTorch step s (fused)"] = r["torch_fused_s"]
        out[f"{r['recipe']}: JAX / PyTorch"] = r["jax_s"] / r["torch_best_s"]
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--recipe", nargs="+", default=list(ts.RECIPES[:2]), choices=ts.RECIPES)
    parser.add_argument("--batch", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-phases", action="store_true", help="time only the whole steps")
    common.add_output_args(parser, out=None)
    args = parser.parse_args(argv)
    result = run_recipes(
        args.recipe, batch=args.batch, repeats=args.repeats, phases=not args.no_phases
    )
    return common.finish(args, "torch_step", result, markdown(result))


if __name__ == "__main__":
    main()
