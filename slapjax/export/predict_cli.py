"""`python -m slapjax predict`: where to stand for a task, from one image, with an export.

    python -m slapjax predict --export runs/smoke/export --image kitchen.jpg \\
        --task "turn on the stove" --task "wash the dishes" [--out plot.png]

Runs the torch predictor (no JAX), prints each task's region in the viewer's egocentric
frame (x forward, y left, z up; metres) and writes a top-down plot around the viewer: the
image as the model saw it (centre crop) beside the floor map with each task's mean and its
1-sigma and 2-sigma circles.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from slapjax import files


def describe(task: str, mean, sigma: float) -> str:
    """One line a person can read: ahead/left distances, range, bearing, height, spread."""
    x, y, z = (float(v) for v in mean)
    side = "left" if y >= 0 else "right"
    bearing = math.degrees(math.atan2(y, x))
    turn = f"{abs(bearing):.0f} deg {'left' if bearing >= 0 else 'right'}"
    return (
        f"{task!r}: stand {x:+.2f} m forward, {abs(y):.2f} m {side} "
        f"({math.hypot(x, y):.2f} m away, {turn}); head {z:+.2f} m from the camera height; "
        f"sigma {sigma:.2f} m"
    )


def plot(path: Path, crop: np.ndarray, image_size: int, tasks, means, sigmas, title: str) -> None:
    """Image crop and top-down map (right to the right, forward up), written atomically."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    fig = Figure(figsize=(13, 5.2), layout="constrained")
    ax_img, ax = fig.subplots(1, 2, width_ratios=(1, 1.35))
    ax_img.imshow(crop, interpolation="nearest" if crop.shape[0] < 128 else "antialiased")
    ax_img.set_title(f"centre crop the model saw (at {image_size} px)")
    ax_img.set_axis_off()

    colours = [f"C{i % 10}" for i in range(len(tasks))]
    # Plot coordinates: u = -y (to the viewer's right), v = x (forward).
    us, vs = -means[:, 1], means[:, 0]
    for task, u, v, s, c in zip(tasks, us, vs, sigmas, colours, strict=True):
        ax.add_patch(Circle((u, v), s, color=c, alpha=0.25, lw=0))
        ax.add_patch(Circle((u, v), 2 * s, fill=False, ec=c, ls="--", lw=1))
        ax.plot([u], [v], "o", color=c, ms=6, label=f"{task} (sigma {s:.2f} m)")
    reach = max([1.0, *(np.hypot(us, vs) + 2.2 * sigmas)]) + 0.3
    # Range rings around the viewer, every metre.
    for r in range(1, int(reach) + 1):
        ax.add_patch(Circle((0, 0), r, fill=False, ec="0.8", lw=0.6))
    ax.annotate(
        "",
        xy=(0, 0.5),
        xytext=(0, 0),
        arrowprops=dict(arrowstyle="-|>", color="k", lw=1.5),
    )
    ax.plot([0], [0], "k^", ms=9, label="viewer (camera), facing up")
    ax.set_xlim(-reach, reach)
    ax.set_ylim(-reach, reach)
    ax.set_aspect("equal")
    ax.axhline(0, color="0.6", lw=0.6)
    ax.axvline(0, color="0.6", lw=0.6)
    ax.set_xlabel("right of the viewer (m)   [= -y]")
    ax.set_ylabel("forward (m)   [= x]")
    ax.set_title("where to stand, top-down (egocentric frame)")
    ax.legend(
        loc="upper left",
        bbox_to_anchor=(1.02, 1.0),
        fontsize=8,
        title="filled: 1 sigma, dashed: 2 sigma",
        title_fontsize=8,
    )
    fig.suptitle(title, fontsize=10)

    files.atomic_save_figure(fig, path, dpi=110)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m slapjax predict",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--export", required=True, help="export folder (python -m slapjax export)")
    parser.add_argument("--image", required=True, help="an image file (any size; centre crop)")
    parser.add_argument("--task", action="append", required=True, help="task text (repeatable)")
    parser.add_argument("--out", default=None, help="plot path (default: <image stem>_slap.png)")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    args = parser.parse_args(argv)

    from PIL import Image, UnidentifiedImageError

    from slapjax.export.torch_predictor import ExportError, SlapPredictor

    try:
        with Image.open(args.image) as image:
            array = np.asarray(image.convert("RGB"))
    except (OSError, UnidentifiedImageError) as e:
        print(f"error: {args.image}: cannot read the image ({e})", file=sys.stderr)
        return 2
    import transformers

    transformers.utils.logging.disable_progress_bar()  # the weight-loading bar, in this CLI
    try:
        predictor = SlapPredictor.from_export(args.export, device=args.device)
    except ExportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    mean, sigma = predictor.predict(array, args.task)
    means, sigmas = mean[0].cpu().numpy(), sigma[0].cpu().numpy()

    h, w = array.shape[:2]
    print(f"{args.image} ({w}x{h}) -> {predictor.image_size} px; egocentric frame, metres:")
    for task, m, s in zip(args.task, means, sigmas, strict=True):
        print("  " + describe(task, m, float(s)))
    out = Path(args.out) if args.out else Path(f"{Path(args.image).stem}_slap.png")
    # The region the model saw, at the image's own resolution (it sees it at image_size).
    short = min(h, w)
    top, left = (h - short) // 2, (w - short) // 2
    crop = array[top : top + short, left : left + short]
    title = f"{Path(args.image).name}, export {args.export}"
    plot(out, crop, predictor.image_size, args.task, means, sigmas, title)
    print(f"plot: {out}")
    return 0
