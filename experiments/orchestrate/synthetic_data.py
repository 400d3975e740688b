"""Making the synthetic kitchens' data and CLIP on demand, for experiments and the demo.

Each step runs only when its output is missing, so a second `make demo` or
`make train EXP=synthetic` reuses what the first one made:

    ROOT/egoexo/      the kitchens in the Ego-Exo4D layout (`data_pipeline synth`)
    ROOT/prepared/   prepared scenes (`data_pipeline prepare`, the real reader)
    ROOT/tfds/       the TFDS dataset of rectified examples (`data_pipeline build`)
    ROOT/tfds/robot_views/   the evaluation's robot views of every kitchen (`robot_views`:
                     `slapjax.evaluators.novel_views.prerender`), so evaluating only reads them

With `images="all"` (every posed frame, `prepare --images all`) the prepared
scenes and the dataset go to another folder (`out`, e.g. ROOT_all/), prepared
from the same ROOT/egoexo/. With `train_views=N` the prepared scenes of the
held-in kitchens also get N rendered robot views per take as training frames
(`python -m data_pipeline robot-views`, `data_pipeline.rendered_views`), before the
build; `out/prepared/robot_views.json` records that the step ran.

The data steps call the functions behind those commands
(`data_pipeline.synth.dataset.generate`, `data_pipeline.prepare.prepare`,
`data_pipeline.builder.build`) and print what the commands print, each after a
line with the flags of the equivalent command. The synthetic CLIP is
pretrained through its command's entry point, `slapjax.clip_pretrain.main`.
"""

from __future__ import annotations

import os
import time

from data_pipeline import builder, egoexo, rendered_views
from data_pipeline import egoexo_layout as layout
from data_pipeline import prepare as prepare_lib
from data_pipeline.scene import SCENES_DIR
from data_pipeline.synth import dataset as synth
from slapjax import clip_pretrain, files, input_pipeline
from slapjax.train import TrainingError


def _announce(what: str, flags: list[str]) -> None:
    print(f"[synthetic] {what}: {' '.join(flags)}", flush=True)


def _has_dataset(tfds_dir: str) -> bool:
    """Whether `build` already wrote a complete dataset below `tfds_dir`."""
    try:
        return (input_pipeline.dataset_dir(tfds_dir) / input_pipeline.TASK_TABLE).exists()
    except (FileNotFoundError, ValueError):
        return False


def make_kitchens(
    raw: str, *, kitchens: int, takes_per_kitchen: int, image_size: int, seed: int
) -> None:
    """`python -m data_pipeline synth` into `raw`."""
    what = "synthetic kitchens"
    _announce(
        what,
        ["--out", raw, "--kitchens", str(kitchens), "--takes-per-kitchen", str(takes_per_kitchen)]
        + ["--seed", str(seed), "--image-size", str(image_size)],
    )
    t0 = time.time()
    try:
        summary = synth.generate(
            raw,
            kitchens=kitchens,
            takes_per_kitchen=takes_per_kitchen,
            seed=seed,
            image_size=image_size,
        )
    except ValueError as e:
        raise TrainingError(f"{what} failed: {e}") from e
    print(synth.summary_line(summary, raw, time.time() - t0))


def prepare_scenes(raw: str, prepared: str, *, image_size: int, images: str = "still") -> None:
    """`python -m data_pipeline prepare` of `raw` (with its rephrasings) into `prepared`."""
    what = "prepare scenes"
    rephrasings = os.path.join(raw, layout.REPHRASINGS_JSON)
    _announce(
        what,
        ["--root", raw, "--out", prepared, "--image-size", str(image_size)]
        + ["--rephrasings", rephrasings]
        + (["--images", images] if images != "still" else []),
    )
    options = prepare_lib.PrepareOptions(
        image_size=image_size, rephrasings=rephrasings, images=images
    )
    try:
        summary = prepare_lib.prepare(raw, prepared, options)
    except (ValueError, egoexo.EgoExoError) as e:
        raise TrainingError(f"{what} failed: {e}") from e
    for line in summary.lines():
        print(line)
    if summary.exit_status:
        raise TrainingError(
            f"{what} failed: {len(summary.problems)} problem(s) (see the error lines above)"
        )


TRAIN_VIEWS_DONE = "robot_views.json"  # in prepared/: the robot-views step ran, with what


def add_train_views(prepared: str, raw: str, *, per_take: int, seed: int, exclude: str) -> None:
    """`python -m data_pipeline robot-views` on `prepared`: rendered training views."""
    what = "render robot views into the training scenes"
    flags = ["--data", prepared, "--ground-truth", raw, "--per-take", str(per_take)]
    flags += ["--seed", str(seed)] + (["--exclude-kitchens", exclude] if exclude else [])
    _announce(what, flags)
    t0 = time.time()
    try:
        n = rendered_views.add_robot_views(
            prepared, raw, per_take=per_take, seed=seed, exclude_kitchens=exclude
        )
    except ValueError as e:  # SceneError and GroundTruthError are ValueErrors
        raise TrainingError(f"{what} failed: {e}") from e
    files.atomic_write_json(
        os.path.join(prepared, TRAIN_VIEWS_DONE),
        {"per_take": per_take, "seed": seed, "exclude_kitchens": exclude, "frames": n},
    )
    print(f"{what}: {n} frames in {time.time() - t0:.0f} s")


def build_dataset(prepared: str, tfds_dir: str, *, seed: int, overwrite: bool = False) -> None:
    """`python -m data_pipeline build` of `prepared` into `tfds_dir`."""
    what = "build TFDS dataset"
    flags = ["--data", prepared, "--out", tfds_dir, "--seed", str(seed)]
    _announce(what, flags + (["--overwrite"] if overwrite else []))
    try:
        path = builder.build(prepared, tfds_dir, seed=seed, overwrite=overwrite)
    except (FileExistsError, ValueError) as e:  # builder.SceneError is a ValueError
        raise TrainingError(f"{what} failed: {e}") from e
    print(builder.summary_line(path))


def render_robot_views(tfds_dir: str, raw: str) -> None:
    """The novel-view cells' robot views of every kitchen, rendered into the dataset's folder."""
    from slapjax.evaluators import novel_views  # the evaluation's own rule and cache

    _announce("render the evaluation's robot views", [novel_views.cache_folder(tfds_dir)])
    t0 = time.time()
    n = novel_views.prerender(tfds_dir, raw)
    print(f"rendered {n} robot views into {novel_views.cache_folder(tfds_dir)} in "
          f"{time.time() - t0:.0f} s")  # fmt: skip


def ensure_data(
    root: str,
    *,
    kitchens: int,
    takes_per_kitchen: int,
    image_size: int,
    seed: int = 0,
    images: str = "still",
    out: str | None = None,
    robot_views: bool = False,
    train_views: int = 0,
    exclude_kitchens: str = "",
) -> str:
    """Generates, prepares and builds the synthetic kitchens under `root`; returns the TFDS dir.

    `images`: prepare's `--images`; `out` (default `root`) holds prepared/ and tfds/;
    `robot_views`: also render the evaluation's robot views (`render_robot_views`);
    `train_views`: rendered training views per take of the kitchens not in
    `exclude_kitchens` (`add_train_views`; 0: none, the scenes as prepared).
    """
    raw = os.path.join(root, "egoexo")
    prepared, tfds_dir = (os.path.join(out or root, d) for d in ("prepared", "tfds"))
    if not os.path.exists(os.path.join(raw, layout.TAKES_JSON)):
        make_kitchens(
            raw,
            kitchens=kitchens,
            takes_per_kitchen=takes_per_kitchen,
            image_size=image_size,
            seed=seed,
        )
    if not os.path.exists(os.path.join(prepared, SCENES_DIR)):
        prepare_scenes(raw, prepared, image_size=image_size, images=images)
    stale = False
    if train_views and not os.path.exists(os.path.join(prepared, TRAIN_VIEWS_DONE)):
        add_train_views(prepared, raw, per_take=train_views, seed=seed, exclude=exclude_kitchens)
        stale = True  # a dataset built before the step lacks the views
    if stale or not _has_dataset(tfds_dir):
        build_dataset(prepared, tfds_dir, seed=seed, overwrite=stale and _has_dataset(tfds_dir))
    if robot_views and not os.path.isdir(os.path.join(tfds_dir, "robot_views")):
        render_robot_views(tfds_dir, raw)
    return tfds_dir


def ensure_clip(root: str, clip_run: str) -> str:
    """Pretrains the synthetic CLIP into `clip_run/clip` when it is missing; returns that folder."""
    folder = os.path.join(clip_run, "clip")
    if not os.path.exists(os.path.join(folder, "config.json")):
        what = "pretrain the synthetic CLIP"
        argv = ["--data", os.path.join(root, "egoexo"), "--out", clip_run]
        _announce(what, argv)
        rc = clip_pretrain.main(argv)
        if rc:
            raise TrainingError(f"{what} failed (exit status {rc}); command: {' '.join(argv)}")
    return folder
