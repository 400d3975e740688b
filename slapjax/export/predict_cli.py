"""`python -m slapjax predict`: where to stand for a task, from one image, with an export.

    python -m slapjax predict --export runs/smoke/export --image kitchen.jpg \\
        --task "turn on the stove" --task "wash the dishes" [--out plot.png] [--json a.json]

Runs the torch predictor (no JAX; `--backend onnxruntime`: the export's ONNX graphs in
onnxruntime, no torch either, for a folder exported with --format onnx or both), prints
each task's region in the viewer's egocentric frame (x forward, y left, z up; metres) and
writes a top-down plot around the viewer: the image as the model saw it (centre crop) beside
the floor map with each task's mean and its 1-sigma and 2-sigma circles. `--json FILE` also
writes the answer as the service gives it:
{"image", "export", "frame", "regions": [{"task", "mean": [x, y, z], "sigma"}, ...]}.

A mixture export (head.json "modes": K > 1) has K weighted regions per task: each task's
line is then the mixture's moment-matched region, followed by one line per mode (heaviest
first, with its weight); the plot draws every mode (its circles shaded by weight, labelled
with it) and marks the moment-matched mean with an x; in the JSON each region also carries
"modes": [{"weight", "mean", "sigma"}, ...], heaviest first. A one-mode export prints,
plots and writes exactly what it did before mixtures.

A heading export (head.json "heading", `--set model.heading=true` at training) also says
which way to face where one stands: each line (each mode's line) ends with the yaw in the
egocentric frame, as "face N deg left/right of the camera's forward" and its von Mises
kappa; the plot draws it as an arrow from each mean (each mode's); the JSON adds
"heading": {"mean", "kappa"} (radians) per region and per mode, as `/v1/predict` does (a
mixture's region carries its heaviest mode's). Exports without a heading answer as before.

Every bad input is one line on stderr and exit status 2, checked before the model loads
where it can be, and nothing is written: an empty or blank --task (its number named), an
--out or --json that cannot be written (a folder, under a file, an unknown plot format, no
write permission), an image that cannot be read or whose mode has no safe 8-bit reading
(`slapjax.images`: 16-bit and [0, 1] float images are scaled, others refused), a
decompression bomb (more pixels than
PIL.Image.MAX_IMAGE_PIXELS; PIL itself only warns below twice that, here it is refused
before decoding), a --device this machine does not have, a broken export, and a region the
model answers with NaN or infinity.

An image whose shorter side is under MIN_IMAGE_SIDE (16) pixels is refused, not upsampled:
stretched to the model's size it is a blur of a few colours, nothing like a training frame,
and the head would still give a confident region for it. The service refuses the same
(its --min-image-side default).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import warnings
from pathlib import Path

import numpy as np

from slapjax import files, images

# Pixels, the shorter side: the service's default --min-image-side (serving.inputs.Limits).
MIN_IMAGE_SIDE = 16


BACKENDS = ("torch", "onnxruntime")


class InputError(Exception):
    """A bad flag or file: the message, one line, names it."""


def describe(task: str, mean, sigma: float) -> str:
    """One line a person can read: ahead/left distances, range, bearing, height, spread."""
    return f"{task!r}: {place(mean, sigma)}"


def place(mean, sigma: float) -> str:
    """Where to stand, in words: ahead/left distances, range, bearing, height, spread."""
    x, y, z = (float(v) for v in mean)
    side = "left" if y >= 0 else "right"
    bearing = math.degrees(math.atan2(y, x))
    turn = f"{abs(bearing):.0f} deg {'left' if bearing >= 0 else 'right'}"
    return (
        f"stand {x:+.2f} m forward, {abs(y):.2f} m {side} "
        f"({math.hypot(x, y):.2f} m away, {turn}); head {z:+.2f} m from the camera height; "
        f"sigma {sigma:.2f} m"
    )


def facing(heading: dict) -> str:
    """Which way to face, in words: the yaw from the camera's forward and its kappa."""
    degrees = math.degrees(heading["mean"])
    side = "left" if degrees >= 0 else "right"
    kappa = heading["kappa"]
    return f"face {abs(degrees):.0f} deg {side} of the camera's forward (kappa {kappa:.1f})"


def _with_facing(text: str, where: dict) -> str:
    return f"{text}; {facing(where['heading'])}" if "heading" in where else text


def describe_region(region: dict) -> list[str]:
    """A region of the JSON answer as lines: its own, then one per mode for a mixture; each
    ends with which way to face when the answer has a heading."""
    if "modes" not in region:
        return [_with_facing(describe(region["task"], region["mean"], region["sigma"]), region)]
    lines = [f"{describe(region['task'], region['mean'], region['sigma'])} (moment-matched)"]
    for k, mode in enumerate(region["modes"], 1):
        line = f"    mode {k}, weight {mode['weight']:.2f}: {place(mode['mean'], mode['sigma'])}"
        lines.append(_with_facing(line, mode))
    return lines


def _arrow(ax, u: float, v: float, yaw: float, colour: str, length: float = 0.4) -> None:
    """An arrow from (u, v) along `yaw` (egocentric: 0 forward, pi / 2 left) on the map,
    whose axes are u = -y (right) and v = x (forward)."""
    du, dv = -math.sin(yaw) * length, math.cos(yaw) * length
    ax.annotate("", xy=(u + du, v + dv), xytext=(u, v),
                arrowprops=dict(arrowstyle="-|>", color=colour, lw=1.2))  # fmt: skip


def plot(
    path: Path,
    crop: np.ndarray,
    image_size: int,
    tasks,
    means,
    sigmas,
    title: str,
    modes=None,
    headings=None,
) -> None:
    """Image crop and top-down map (right to the right, forward up), written atomically.

    `modes`: for a mixture, each task's list of {"weight", "mean", "sigma"} (the JSON
    answer's); every mode is drawn and `means` (the moment-matched ones) marked with an x.
    `headings`: for a one-mode heading export, each task's {"mean", "kappa"}, drawn as an
    arrow from its mean (a mixture's modes carry their own "heading").
    """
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
    if modes is None:
        for task, u, v, s, c in zip(tasks, us, vs, sigmas, colours, strict=True):
            ax.add_patch(Circle((u, v), s, color=c, alpha=0.25, lw=0))
            ax.add_patch(Circle((u, v), 2 * s, fill=False, ec=c, ls="--", lw=1))
            ax.plot([u], [v], "o", color=c, ms=6, label=f"{task} (sigma {s:.2f} m)")
        for u, v, c, h in zip(us, vs, colours, headings or [], strict=False):
            _arrow(ax, u, v, h["mean"], c)
        reach = max([1.0, *(np.hypot(us, vs) + 2.2 * sigmas)]) + 0.3
    else:
        reach = 1.0
        for task, u, v, c, task_modes in zip(tasks, us, vs, colours, modes, strict=True):
            for k, mode in enumerate(task_modes):
                (mx, my, _), s, w = mode["mean"], mode["sigma"], mode["weight"]
                mu, mv = -my, mx
                ax.add_patch(Circle((mu, mv), s, color=c, alpha=0.1 + 0.4 * w, lw=0))
                ax.add_patch(Circle((mu, mv), 2 * s, fill=False, ec=c, ls="--", lw=1))
                label = f"{task} ({len(task_modes)} modes)" if k == 0 else None
                ax.plot([mu], [mv], "o", color=c, ms=3 + 6 * w, label=label)
                ax.annotate(f"{w:.2f}", (mu, mv), xytext=(4, 4), textcoords="offset points",
                            fontsize=7, color=c)  # fmt: skip
                reach = max(reach, math.hypot(mu, mv) + 2.2 * s)
                if "heading" in mode:
                    _arrow(ax, mu, mv, mode["heading"]["mean"], c)
            ax.plot([u], [v], "x", color=c, ms=7, mew=1.5)
        ax.plot([], [], "kx", ms=7, label="moment-matched mean (may lie between modes)")
        reach = max(reach, *np.hypot(us, vs)) + 0.3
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
    if headings is not None or (modes and any("heading" in m for row in modes for m in row)):
        ax.plot([], [], "k", marker=">", ms=5, lw=1.2, label="arrows: which way to face there")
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
        title="filled: 1 sigma, dashed: 2 sigma"
        + ("" if modes is None else "\nnumbers: mode weights (darker: heavier)"),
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
    parser.add_argument(
        "--json", default=None, help="also write the answer as JSON (the service's regions)"
    )
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    parser.add_argument(
        "--backend",
        default="torch",
        choices=BACKENDS,
        help="torch (the default) or onnxruntime (the export's onnx/ graphs)",
    )
    args = parser.parse_args(argv)
    try:
        return predict(args)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def check_tasks(tasks: list[str]) -> None:
    from slapjax.export import export_folder

    for i, task in enumerate(tasks, 1):
        if not export_folder.clean_text(task):  # no text left: "", spaces, "&nbsp;"
            raise InputError(
                f"--task {i} of {len(tasks)}: empty or only whitespace ({task!r}); "
                "give the task as text"
            )


def check_out(out: Path) -> None:
    """`out` can be written: a known plot format, not a folder, under a writable folder.

    The folders it needs are created when the plot is written (as before); here only the
    nearest existing one is checked, so nothing is made for a run that then fails.
    """
    from matplotlib.backend_bases import FigureCanvasBase

    fmt = out.suffix.lstrip(".").lower() or "png"
    known = FigureCanvasBase.get_supported_filetypes()
    if fmt not in known:
        raise InputError(
            f"--out {out}: unknown plot format {fmt!r} (known: {', '.join(sorted(known))})"
        )
    check_writable(out, "--out")


def check_writable(out: Path, flag: str) -> None:
    """`out` can be written as a file: not a folder, under a (future) writable folder."""
    if out.is_dir():
        what = "the plot's" if flag == "--out" else "a"
        raise InputError(f"{flag} {out}: is a folder; give {what} file name")
    if out.exists() and not os.access(out, os.W_OK):
        raise InputError(f"{flag} {out}: the file exists and cannot be written (permissions)")
    folder = out.absolute().parent
    while not folder.exists():
        folder = folder.parent
    if not folder.is_dir():
        raise InputError(f"{flag} {out}: {folder} is a file, not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"{flag} {out}: the folder {folder} cannot be written (permissions)")


def read_image(path: str) -> np.ndarray:
    """The image as uint8 RGB [H, W, 3]; its size is checked from the header, then decoded."""
    from PIL import Image, UnidentifiedImageError

    limit = Image.MAX_IMAGE_PIXELS
    try:
        # PIL raises DecompressionBombError past twice its limit and only warns past it:
        # the warning is an error here too, so nothing over the limit is ever decoded.
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            image = Image.open(path)
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as e:
        raise InputError(
            f"{path}: refused before decoding, more pixels than PIL.Image.MAX_IMAGE_PIXELS "
            f"= {limit} ({e})"
        ) from None
    except (OSError, UnidentifiedImageError) as e:
        raise InputError(f"{path}: cannot read the image ({e})") from None
    with image:
        width, height = image.size
        if min(width, height) < MIN_IMAGE_SIDE:
            raise InputError(
                f"{path}: {width}x{height} is too small; the shorter side must be at least "
                f"{MIN_IMAGE_SIDE} pixels (small images are refused, not upsampled)"
            )
        try:  # the project's one rule for modes and bit depths (a 16-bit PNG is scaled)
            return images.rgb8(image)
        except images.UnsupportedImage as e:
            raise InputError(f"{path}: {e}") from None
        except (OSError, ValueError, SyntaxError) as e:  # truncated or corrupted data
            raise InputError(f"{path}: cannot decode the image ({e})") from None


def predict(args) -> int:
    """The command after parsing; InputError for every bad input (see the module docstring)."""
    out = Path(args.out) if args.out else Path(f"{Path(args.image).stem}_slap.png")
    # The cheap checks first, so a bad flag never waits for the model to load.
    check_tasks(args.task)
    check_out(out)
    if args.json:
        check_writable(Path(args.json), "--json")
    array = read_image(args.image)

    from slapjax.export import export_folder

    predictor = load_predictor(args.export, args.backend, args.device)
    heading = bool(getattr(predictor, "heading", False))  # ONNX exports have none
    try:
        if heading:  # the service's program: the regions' outputs, then (mean yaw, kappa)
            rows = predictor.predict_each(array, [args.task], with_heading=True)
            output = tuple(_numpy(t) for t in rows[0])
        elif predictor.modes == 1:
            output = tuple(_numpy(t[0]) for t in predictor.predict(array, args.task))
        else:
            output = tuple(_numpy(t[0]) for t in predictor.predict_modes(array, args.task))
    except export_folder.NonFiniteError as e:  # nothing printed, nothing plotted
        raise InputError(f"{args.image}: {e}") from None
    from slapjax.export.serving import answers

    regions = answers.regions(args.task, output, heading)
    headings = None
    if predictor.modes == 1:
        means, sigmas = output[:2]
        modes = None
        if heading:
            headings = [r["heading"] for r in regions]
    else:  # the moment-matched regions, and every mode
        means = np.array([r["mean"] for r in regions])
        sigmas = np.array([r["sigma"] for r in regions])
        modes = [r["modes"] for r in regions]

    h, w = array.shape[:2]
    print(f"{args.image} ({w}x{h}) -> {predictor.image_size} px; egocentric frame, metres:")
    for region in regions:  # the JSON's numbers, so the lines and the file agree
        print("\n".join("  " + line for line in describe_region(region)))
    # The region the model saw, at the image's own resolution (it sees it at image_size).
    short = min(h, w)
    top, left = (h - short) // 2, (w - short) // 2
    crop = array[top : top + short, left : left + short]
    title = f"{Path(args.image).name}, export {args.export}"
    try:
        plot(out, crop, predictor.image_size, args.task, means, sigmas, title, modes, headings)
    except OSError as e:  # e.g. the disk filled up; the atomic write left nothing behind
        raise InputError(f"--out {out}: cannot write the plot ({e})") from None
    print(f"plot: {out}")
    if args.json:
        answer = {
            "image": str(args.image),
            "export": str(args.export),
            "frame": answers.FRAME,
            "regions": regions,
        }
        try:
            files.atomic_write_json(args.json, answer)
        except OSError as e:
            raise InputError(f"--json {args.json}: cannot write it ({e})") from None
        print(f"json: {args.json}")
    return 0


def load_predictor(export: str, backend: str, device: str):
    """The export's predictor for `backend`: torch's `SlapPredictor` or `OnnxPredictor`."""
    from slapjax.export import export_folder

    if backend == "onnxruntime":
        from slapjax.export import onnx_predictor

        try:
            return onnx_predictor.OnnxPredictor.from_export(export, device=device)
        except ValueError as e:  # ExportError, and a --device onnxruntime cannot run on
            raise InputError(str(e)) from None
        except OSError as e:  # the tokenizer's BPE file missing
            raise InputError(str(e)) from None
    import transformers

    from slapjax.export import torch_predictor as tp

    try:
        device = tp.resolve_device(device)
    except ValueError as e:  # "device 'cuda': cuda is not available on this machine ..."
        raise InputError(str(e)) from None
    transformers.utils.logging.disable_progress_bar()  # the weight-loading bar, in this CLI
    try:
        return tp.SlapPredictor.from_export(export, device=device)
    except (export_folder.ExportError, OSError) as e:  # OSError: the tokenizer's BPE file
        raise InputError(str(e)) from None


def _numpy(value) -> np.ndarray:
    """A torch tensor (any device) or a numpy array, as numpy."""
    return value.cpu().numpy() if hasattr(value, "cpu") else np.asarray(value)
