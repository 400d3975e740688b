"""Times the CLIP image tower (E_V) in JAX against transformers' PyTorch model, same run.

    .venv/bin/python -m benchmarks.clip_tower [--batch 32] [--repeats 3] [--preset vit_b32]

Both frameworks get the same random weights (the transformers model's, converted with
`slapjax.clip.params_from_hf_state_dict`) and the same preprocessed pixels, and the script
first checks that they agree. Measured: forward (projected image embedding) and
forward+backward (gradient of the mean squared embedding with respect to every vision-tower
parameter). Each number is the median wall time of `--repeats` runs after one warm-up run
(which includes JAX's compilation, reported separately), the four timed round-robin. The
last column is PyTorch time / JAX time: above 1 means JAX is faster.
"""

from __future__ import annotations

import argparse
import os
import statistics

from benchmarks import common

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def run(batch: int = 32, repeats: int = 3, preset: str = "vit_b32", seed: int = 0) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np
    import torch
    import transformers

    import slapjax.clip as clip

    config = clip.preset(preset)
    torch.manual_seed(seed)
    model = transformers.CLIPModel(transformers.CLIPConfig(**config.to_hf())).eval()
    state = {k: v.detach().numpy() for k, v in model.state_dict().items()}
    params = clip.params_from_hf_state_dict(config, state)
    vision = jax.tree.map(
        jnp.asarray, {k: params[k] for k in ("vision_model", "visual_projection")}
    )
    size = config.vision.image_size
    pixels = np.random.default_rng(seed).normal(size=(batch, size, size, 3)).astype(np.float32)
    pixels_jax = jnp.asarray(pixels)
    pixels_torch = torch.from_numpy(np.ascontiguousarray(pixels.transpose(0, 3, 1, 2)))

    # ---------------------------------------------------------------- JAX
    forward = jax.jit(lambda p, x: clip.encode_image(p, config, x))
    loss = lambda p, x: jnp.mean(clip.encode_image(p, config, x) ** 2)
    forward_backward = jax.jit(jax.value_and_grad(loss))

    with common.timer() as compile_fwd:
        ours = np.asarray(jax.block_until_ready(forward(vision, pixels_jax)))
    with common.timer() as compile_bwd:
        jax.block_until_ready(forward_backward(vision, pixels_jax))

    # ---------------------------------------------------------------- PyTorch
    def torch_forward():
        with torch.no_grad():
            return model.get_image_features(pixel_values=pixels_torch).pooler_output

    def torch_forward_backward():
        model.zero_grad(set_to_none=True)
        out = model.get_image_features(pixel_values=pixels_torch).pooler_output
        (out**2).mean().backward()

    reference = torch_forward().numpy()
    # Round-robin, after one warm-up round, so that load hits both frameworks alike.
    wall, _ = common.interleaved(
        {
            "jax_fwd": lambda: jax.block_until_ready(forward(vision, pixels_jax)),
            "jax_bwd": lambda: jax.block_until_ready(forward_backward(vision, pixels_jax)),
            "torch_fwd": torch_forward,
            "torch_bwd": torch_forward_backward,
        },
        repeats,
        warmup=1,
    )
    t = {k: statistics.median(v) for k, v in wall.items()}

    return {
        "preset": preset,
        "batch": batch,
        "repeats": repeats,
        "jax_device": str(jax.devices()[0]),
        "torch_threads": torch.get_num_threads(),
        "torch_attention": model.config._attn_implementation,
        "max_abs_diff": float(np.abs(ours - reference).max()),
        "jax_compile_s": (compile_fwd.s, compile_bwd.s),
        "forward_s": (t["jax_fwd"], t["torch_fwd"]),
        "forward_backward_s": (t["jax_bwd"], t["torch_bwd"]),
    }


def markdown(r: dict) -> str:
    lines = [
        f"CLIP image tower {r['preset']}, batch {r['batch']}, median of {r['repeats']}; "
        f"JAX on {r['jax_device']}, PyTorch {r['torch_threads']} threads "
        f"({r['torch_attention']} attention); max abs(JAX - PyTorch) = {r['max_abs_diff']:.2e}; "
        f"JAX compile: forward {r['jax_compile_s'][0]:.1f} s, "
        f"forward+backward {r['jax_compile_s'][1]:.1f} s",
        "",
        "| pass | JAX ms | PyTorch ms | PyTorch / JAX |",
        "|---|---|---|---|",
    ]
    for label, key in (("forward", "forward_s"), ("forward+backward", "forward_backward_s")):
        jax_s, torch_s = r[key]
        lines.append(
            f"| {label} | {jax_s * 1e3:.1f} | {torch_s * 1e3:.1f} | {torch_s / jax_s:.2f} |"
        )
    return "\n".join(lines) + "\n"


def figures(r: dict) -> dict:
    return {
        "forward PyTorch / JAX": r["forward_s"][1] / r["forward_s"][0],
        "forward+backward PyTorch / JAX": r["forward_backward_s"][1] / r["forward_backward_s"][0],
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--preset", default="vit_b32")
    common.add_output_args(parser, out=None)
    args = parser.parse_args(argv)
    r = run(args.batch, args.repeats, args.preset)
    text = markdown(r)
    print(text)
    return common.finish(args, "clip_tower", r, text)


if __name__ == "__main__":
    main()
