"""`prepare --images still|all` and the `still` flag through the TFDS build.

`--images still` (the default) must write exactly the scenes it always wrote: the
same bytes as a run without the flag, and exactly the still part of what `--images
all` writes (its frames with `still` true, without the fields `all` adds). `--images
all` keeps every frame with a pose on the stride, flags each by prepare's speed rule
(and, on the reader fixture, by the fixture's own truth of who stands still), and
fits the same regions and modes. The build carries the flag as a feature and a
metadata column (True throughout for a dataset built before it).
"""

from __future__ import annotations

import json
import pathlib

import egoexo_fixture as fx
import numpy as np
import pytest
import tensorflow_datasets as tfds

from data_pipeline import builder, prepare
from data_pipeline.synth import dataset
from data_pipeline.take_to_scene import PrepareOptions
from slapjax import input_pipeline as ip

TINY = dict(
    kitchens=1,
    takes_per_kitchen=2,
    seed=5,
    image_size=32,
    fps=10.0,
    keystep_range=(3, 4),
    progress=False,
)
THRESHOLD = PrepareOptions().velocity_threshold


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    """{name: (root, prepare flags)}: tiny synthetic kitchens and the reader fixture."""
    synth = tmp_path_factory.mktemp("synth_images")
    dataset.generate(synth, **TINY)
    egoexo = tmp_path_factory.mktemp("egoexo_images")
    truths = fx.build(egoexo)
    return {
        "synthetic": (
            synth,
            ["--rephrasings", str(synth / "rephrasings.json"), "--image-size", "32"],
            None,
        ),
        # Stride 1: every posed frame of the fixture is kept with --images all.
        "egoexo": (
            egoexo,
            ["--image-size", "16", "--min-still-frames", "5", "--frame-stride", "1"],
            truths,
        ),
    }


def _prepare(root, out, flags) -> pathlib.Path:
    assert prepare.main(["--root", str(root), "--out", str(out), *flags]) == 0
    return pathlib.Path(out)


def _files(out: pathlib.Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def _still_part(scene: dict) -> dict:
    """What --images still writes, from a scene of --images all: its still frames only."""
    frames = [{k: v for k, v in f.items() if k != "still"} for f in scene["frames"] if f["still"]]
    kept = {f["index"] for f in frames}
    stats = {k: v for k, v in scene["stats"].items() if k != "images"}
    stats["kept_frames"] = len(frames)
    tasks = [dict(t, frames=[i for i in t["frames"] if i in kept]) for t in scene["tasks"]]
    return dict(scene, frames=frames, tasks=tasks, stats=stats)


@pytest.fixture(scope="module")
def prepared(sources, tmp_path_factory):
    """{source: (default out, still out, all out)}."""
    out = {}
    for name, (root, flags, _) in sources.items():
        tmp = tmp_path_factory.mktemp(f"prepared_{name}")
        out[name] = tuple(
            _prepare(root, tmp / sub, flags + extra)
            for sub, extra in (
                ("default", []),
                ("still", ["--images", "still"]),
                ("all", ["--images", "all"]),
            )
        )
    return out


@pytest.mark.parametrize("source", ["synthetic", "egoexo"])
def test_still_writes_what_prepare_always_wrote(prepared, source):
    default, still, every = prepared[source]
    assert _files(default) == _files(still)  # every byte of every scene.json and JPEG
    scenes = sorted(p.parent.name for p in still.glob("scenes/*/scene.json"))
    assert scenes and scenes == sorted(p.parent.name for p in every.glob("scenes/*/scene.json"))
    for name in scenes:
        text = (still / "scenes" / name / "scene.json").read_text()
        scene = json.loads(text)
        assert all("still" not in f for f in scene["frames"]) and "images" not in scene["stats"]
        # The still scene is the still part of the `all` scene, byte for byte.
        full = json.loads((every / "scenes" / name / "scene.json").read_text())
        assert json.dumps(_still_part(full), indent=1) == text


@pytest.mark.parametrize("source", ["synthetic", "egoexo"])
def test_all_keeps_every_posed_frame_with_the_same_regions(prepared, sources, source):
    _, still, every = prepared[source]
    truths = {t.spec.take_name: t for t in sources[source][2] or []}
    moving = 0
    for path in sorted(every.glob("scenes/*/scene.json")):
        full = json.loads(path.read_text())
        part = json.loads((still / "scenes" / path.parent.name / "scene.json").read_text())
        index = [f["index"] for f in full["frames"]]
        assert set(f["index"] for f in part["frames"]) < set(index)  # a strict superset
        for f in full["frames"]:
            assert f["still"] is (f["speed"] < THRESHOLD), f
            assert f["index"] % full["stats"]["frame_stride"] == 0
        moving += sum(not f["still"] for f in full["frames"])
        assert full["stats"]["images"] == "all"
        assert full["stats"]["kept_frames"] == len(full["frames"])
        # Regions and modes are fitted to the still frames whatever becomes an image.
        keys = ("id", "mean", "sigma", "modes", "num_still_frames", "segments", "rephrasings")
        assert [{k: t[k] for k in keys} for t in full["tasks"]] == [
            {k: t[k] for k in keys} for t in part["tasks"]
        ]
        assert full["dropped_tasks"] == part["dropped_tasks"]
        # Shared frames are the same JPEGs.
        for f in part["frames"]:
            a = (path.parent / f["file"]).read_bytes()
            assert a == (still / "scenes" / path.parent.name / f["file"]).read_bytes()
        truth = truths.get(full["take_name"])
        if truth is not None:  # the reader fixture knows which frames stand still
            assert {f["index"]: f["still"] for f in full["frames"]} == {
                i: truth.still(i) for i in index
            }
            # Stride 1: every frame with a pose is kept.
            assert len(index) == full["stats"]["frames"] - full["stats"]["frames_without_pose"]
    assert moving > 0


def test_bad_images_flag_is_one_line(sources, tmp_path, capsys):
    root, flags, _ = sources["synthetic"]
    with pytest.raises(SystemExit):
        prepare.main(["--root", str(root), "--out", str(tmp_path), "--images", "moving"])
    err = capsys.readouterr().err
    assert "--images" in err and "moving" in err
    with pytest.raises(ValueError, match="--images"):
        PrepareOptions(images="moving").check()


def test_build_carries_still(prepared, tmp_path):
    _, still, every = prepared["synthetic"]
    path = builder.build(every, tmp_path / "all")
    meta = ip.example_metadata(path)
    scenes = {p.parent.name: json.loads(p.read_text()) for p in every.glob("scenes/*/scene.json")}
    flags = {(s["take_name"], f["index"]): f["still"] for s in scenes.values() for f in s["frames"]}
    keys = zip(meta["take_name"], meta["frame_index"].tolist(), strict=True)
    got = dict(zip(keys, meta["still"].tolist(), strict=True))
    assert got == flags
    assert meta["still"].dtype == np.bool_ and not meta["still"].all()
    info = tfds.builder_from_directory(str(path)).info
    assert "still" in info.features
    metadata = json.loads((path / "metadata.json").read_text())
    assert metadata["images"] == "all" and metadata["num_still_images"] == sum(flags.values())
    # The held-out block is still one consecutive 10% of each take's images, moving or not.
    table = ip.load_task_table(path)
    for take in table["takes"]:
        rows = meta["take_name"] == take["take_name"]
        assert rows.sum() == take["num_images"] == len(scenes[take["take_name"]]["frames"])
        held = np.sort(meta["frame_index"][rows & meta["heldout"]])
        order = [f["index"] for f in scenes[take["take_name"]]["frames"]]
        start = order.index(held[0])
        assert held.tolist() == order[start : start + len(held)]
        assert len(held) == max(1, round(0.1 * len(order)))
    # Batches are as before: the flag is metadata, selectable with example_filter.
    assert "still" not in next(iter(ip.make_eval_loader(path, batch_size=4, **_ONE)))
    moving = ip.select_examples(path, example_filter=lambda row: not row["still"])
    assert len(moving) == int((~meta["still"]).sum())
    # A dataset of still scenes: every image still, metadata "still".
    path = builder.build(still, tmp_path / "still")
    assert ip.example_metadata(path)["still"].all()
    assert json.loads((path / "metadata.json").read_text())["images"] == "still"


_ONE = dict(process_index=0, process_count=1)


class _BeforeStill(builder.SlapScenes):
    """The builder as it was before the `still` feature."""

    def _info(self):
        info = super()._info()
        features = {k: v for k, v in info.features.items() if k != "still"}
        return tfds.core.DatasetInfo(
            builder=self, features=tfds.features.FeaturesDict(features), metadata=info.metadata
        )

    def _generate_examples(self):
        for key, ex in super()._generate_examples():
            yield key, {k: v for k, v in ex.items() if k != "still"}


def test_a_dataset_without_still_reads_as_all_still(prepared, tmp_path):
    b = _BeforeStill(scenes_dir=prepared["synthetic"][2], data_dir=tmp_path)
    builder._prepare(b)
    path = pathlib.Path(str(b.data_path))
    meta = ip.example_metadata(path)
    assert "still" not in tfds.builder_from_directory(str(path)).info.features
    assert meta["still"].dtype == np.bool_ and meta["still"].all()
    assert len(meta["still"]) == len(meta["kitchen"])


def test_experiments_name_the_images_and_check_the_dataset(prepared, tmp_path):
    from experiments import base, synthetic
    from slapjax import config as cfg

    c = cfg.load_experiment("synthetic")  # the recipe trains on every posed frame
    assert c.data.images == "all" and c.data.dir == "data/synthetic_all/tfds"
    assert c.train.epochs == synthetic.EPOCHS["all"]
    still = cfg.load_experiment("synthetic", "images=still")  # the paper's images
    assert (
        still.data.dir == "data/synthetic/tfds" and still.train.epochs == synthetic.EPOCHS["still"]
    )
    assert cfg.load_experiment("synthetic", "images=still,epochs=7").train.epochs == 7
    assert synthetic.data_root("data/synthetic", "all") == "data/synthetic_all"
    assert cfg.load_experiment("ev_frozen", "parent=synthetic,images=all").data.images == "all"
    with pytest.raises(cfg.ConfigError, match="images='moving'"):
        cfg.load_experiment("base", "images=moving")
    # base's prepare hook: the dataset's metadata must say what data.images says.
    path = builder.build(prepared["synthetic"][2], tmp_path / "tfds")
    config = cfg.load_experiment("base", f"data={path},images=all")
    base.prepare(config)
    with pytest.raises(cfg.ConfigError, match="its images are 'all'.*data.images is 'still'"):
        base.prepare(cfg.load_experiment("base", f"data={path}"))
    base.prepare(cfg.load_experiment("base", f"data={tmp_path / 'missing'}"))  # trainer's job
