"""Making the synthetic kitchens' data and CLIP on demand, for experiments and the demo.

Each step runs only when its output is missing, so a second `make demo` or
`make train EXP=synthetic` reuses what the first one made:

    ROOT/egoexo/      the kitchens in the Ego-Exo4D layout (`data_pipeline synth`)
    ROOT/prepared/   prepared scenes (`data_pipeline prepare`, the real reader)
    ROOT/tfds/       the TFDS dataset of rectified examples (`data_pipeline build`)

The steps call the same command-line entry points a user would type.
"""

from __future__ import annotations

import os

from slapjax.train import TrainingError


def _run(module_main, argv: list[str], what: str) -> None:
    print(f"[synthetic] {what}: {' '.join(argv)}", flush=True)
    rc = module_main(argv)
    if rc:
        raise TrainingError(f"{what} failed (exit status {rc}); command: {' '.join(argv)}")


def _has_dataset(tfds_dir: str) -> bool:
    """Whether `build` already wrote a complete dataset below `tfds_dir`."""
    from slapjax import input_pipeline

    try:
        return (input_pipeline.dataset_dir(tfds_dir) / input_pipeline.TASK_TABLE).exists()
    except (FileNotFoundError, ValueError):
        return False


def ensure_data(
    root: str,
    *,
    kitchens: int,
    takes_per_kitchen: int,
    image_size: int,
    seed: int = 0,
    synth_args: tuple[str, ...] = (),
    prepare_args: tuple[str, ...] = (),
) -> str:
    """Generates, prepares and builds the synthetic kitchens under `root`; returns the TFDS dir."""
    from data_pipeline import builder, prepare
    from data_pipeline.synth import cli as synth_cli

    raw, prepared, tfds_dir = (os.path.join(root, d) for d in ("egoexo", "prepared", "tfds"))
    if not os.path.exists(os.path.join(raw, "takes.json")):
        _run(
            synth_cli.main,
            [
                "--out",
                raw,
                "--kitchens",
                str(kitchens),
                "--takes-per-kitchen",
                str(takes_per_kitchen),
                "--seed",
                str(seed),
                "--image-size",
                str(image_size),
                *synth_args,
            ],
            "synthetic kitchens",
        )
    if not os.path.exists(os.path.join(prepared, "scenes")):
        rephrasings = os.path.join(raw, "rephrasings.json")
        _run(
            prepare.main,
            [
                "--root",
                raw,
                "--out",
                prepared,
                "--image-size",
                str(image_size),
                "--rephrasings",
                rephrasings,
                *prepare_args,
            ],
            "prepare scenes",
        )
    if not _has_dataset(tfds_dir):
        _run(
            builder.main,
            ["--data", prepared, "--out", tfds_dir, "--seed", str(seed)],
            "build TFDS dataset",
        )
    return tfds_dir


def ensure_clip(root: str, clip_run: str) -> str:
    """Pretrains the synthetic CLIP into `clip_run/clip` when it is missing; returns that folder."""
    from slapjax import clip_pretrain

    folder = os.path.join(clip_run, "clip")
    if not os.path.exists(os.path.join(folder, "config.json")):
        _run(
            clip_pretrain.main,
            ["--data", os.path.join(root, "egoexo"), "--out", clip_run],
            "pretrain the synthetic CLIP",
        )
    return folder
