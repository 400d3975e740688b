"""The experiment config system and its error messages."""

import pytest

from slapjax import config as cfg


def test_base_holds_the_paper_recipe():
    c = cfg.load_experiment("base")
    assert c.clip.preset == "vit_b32"
    assert c.model.train_vision is True
    assert c.model.head_depth == 4
    assert c.train.epochs == 150
    rules = dict(c.freeze_rules)
    assert rules["clip/text_model/.*"] == "frozen" and rules["clip/vision_model/.*"] == "train"


def test_dataset_properties_are_not_training_fields():
    # The still-frame threshold, the task split and the held-out block are chosen when the
    # dataset is prepared and built; a training field of the same name would do nothing.
    for field in ("velocity_threshold", "seen_fraction", "heldout_fraction", "split_seed"):
        with pytest.raises(cfg.ConfigError, match=f"data has no '{field}'"):
            cfg.load_experiment("base", None, [f"data.{field}=1"])


def test_arg_string_types_come_from_defaults():
    c = cfg.load_experiment("base", "runlocal,data=/tmp/x")
    assert c.train.epochs == 1 and c.data.dir == "/tmp/x"
    a = cfg.parse_arg("lr=3e-4,steps=7,flag,name=foo", lr=1e-3, steps=1, flag=False, name="")
    assert a.lr == 3e-4 and isinstance(a.lr, float) and a.steps == 7 and a.flag is True
    assert a.name == "foo"


def test_overrides_are_typed():
    c = cfg.load_experiment(
        "base",
        None,
        ["train.batch_size=8", "optim.lr=0.5", "model.train_vision=false", "data.dir=/d"],
    )
    assert c.train.batch_size == 8 and c.optim.lr == 0.5 and c.model.train_vision is False
    assert c.data.dir == "/d"


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: cfg.load_experiment("nope"), r"unknown experiment 'nope'; valid: .*base"),
        (
            lambda: cfg.load_experiment("base", "runlokal"),
            r"unknown experiment argument 'runlokal'; "
            r"valid: clip, clip_preset, data, images, runlocal",
        ),
        (lambda: cfg.load_experiment("base", "data"), r"needs a value"),
        (
            lambda: cfg.load_experiment("base", None, ["train.bach_size=3"]),
            r"unknown config field 'train.bach_size': train has no 'bach_size'; "
            r"valid: .*batch_size",
        ),
        (
            lambda: cfg.load_experiment("base", None, ["trian.epochs=3"]),
            r"the config has no 'trian'; valid: .*train",
        ),
        (
            lambda: cfg.load_experiment("base", None, ["train.batch_size=big"]),
            r"config field 'train.batch_size': expected an int, got 'big'",
        ),
        (
            lambda: cfg.load_experiment("base", None, ["model.train_vision=maybe"]),
            r"expected a bool",
        ),
        (
            lambda: cfg.load_experiment("base", None, ["optim.lr"]),
            r"must look like field.path=value",
        ),
        (
            lambda: cfg.load_experiment("base", None, ["train=3"]),
            r"is a group; set one of: .*train.epochs",
        ),
    ],
)
def test_failures_name_the_problem(call, message):
    with pytest.raises(cfg.ConfigError, match=message):
        call()


def test_loaded_config_is_locked():
    c = cfg.load_experiment("base")
    with pytest.raises(AttributeError):
        c.train.new_field = 1


def test_clip_preset_names_the_random_towers_architecture():
    assert cfg.load_experiment("base").clip.preset == "vit_b32"
    assert cfg.load_experiment("base", "clip_preset=vit_l14_336").clip.preset == "vit_l14_336"
    # The switch and the dotted override reach the same field.
    dotted = cfg.load_experiment("base", None, ["clip.preset=vit_l14_336"])
    assert dotted.clip.preset == "vit_l14_336"
    with pytest.raises(cfg.ConfigError, match=r"clip='/ckpt' and clip_preset='vit_l14'"):
        cfg.load_experiment("base", "clip=/ckpt,clip_preset=vit_l14")


def test_an_unknown_clip_preset_names_the_field_and_the_presets():
    import jax

    from slapjax import train_step

    config = cfg.load_experiment("base", "clip_preset=vit_h14", ["clip.require_init=false"])
    with pytest.raises(train_step.TrainingError, match=r"clip.preset: .*'vit_h14'.*vit_l14_336"):
        train_step.init_clip(config, jax.random.key(0))


def test_a_dataset_of_another_image_size_is_announced_with_the_fix():
    from slapjax import model

    assert model.resize_notice(224, 224) is None
    assert model.resize_notice(None, 336) is None  # older datasets record no size
    notice = model.resize_notice(224, 336)
    assert "224 px images are upsampled to the tower's 336 px" in notice
    assert "--image-size 336" in notice
    assert "downsampled" in model.resize_notice(448, 224)
