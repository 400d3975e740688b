"""Experiments as code: loading `experiments/<name>.py` (or another file) and overriding fields.

An experiment file defines `get_config(arg)` returning an ml_collections
ConfigDict. `arg` is a short string of switches and values,
`"runlocal,lr=3e-4"`, that `parse_arg` turns into a ConfigDict whose types come
from the defaults the experiment declares (big_vision's convention). On top of
that, any field can be overridden from the command line with dotted paths,
`train.batch_size=32`, parsed against the type of the current value.

An experiment is named (`smoke`: experiments/smoke.py) or given by the path of its file
(`experiments/smoke.py`, or a file elsewhere; big_vision's `--config` habit), and found by
`experiment_module`, the one place slapjax reaches the experiments layer.

Every mistake (unknown experiment, unknown field, badly typed value) raises
`ConfigError` with a message that names the problem and lists valid choices.
"""

from __future__ import annotations

import ast
import hashlib
import importlib
import importlib.util
import math
import os
import pathlib
import pkgutil
import sys
import types
from collections.abc import Iterable
from typing import Any

import ml_collections

# Experiments sit above slapjax (they import it), so they are found by name or path through
# `experiment_module`, never imported statically.
EXPERIMENTS = "experiments"

_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


class ConfigError(ValueError):
    """A bad experiment name, field or value."""


def _parse_value(text: str, default: Any, what: str):
    """Parses `text` as the type of `default`; `what` names the field for errors."""
    if isinstance(default, bool):
        low = text.lower()
        if low in _TRUE:
            return True
        if low in _FALSE:
            return False
        raise ConfigError(f"{what}: expected a bool (true/false), got {text!r}")
    if isinstance(default, int):
        try:
            return int(text)
        except ValueError:
            raise ConfigError(f"{what}: expected an int, got {text!r}") from None
    if isinstance(default, float):
        try:
            return float(text)
        except ValueError:
            raise ConfigError(f"{what}: expected a float, got {text!r}") from None
    if isinstance(default, str):
        return text
    if default is None or isinstance(default, (tuple, list, dict)):
        # Structured or unset fields take Python literals; bare words stay strings.
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            if default is not None:
                raise ConfigError(
                    f"{what}: expected a Python literal like {default!r}, got {text!r}"
                ) from None
            return text
        if default is not None and not isinstance(value, type(default)):
            if isinstance(default, tuple) and isinstance(value, list):
                return tuple(value)
            raise ConfigError(f"{what}: expected a {type(default).__name__}, got {text!r}")
        return value
    raise ConfigError(f"{what}: fields of type {type(default).__name__} cannot be overridden")


def parse_arg(arg: str | None, **defaults) -> ml_collections.ConfigDict:
    """Parses `"flag,key=value,..."` against `defaults` (their types are kept).

    A bare `flag` sets a bool default to True. Unknown keys fail and list the
    valid ones.
    """
    out = dict(defaults)
    for item in filter(None, (s.strip() for s in (arg or "").split(","))):
        key, sep, text = item.partition("=")
        key = key.strip()
        if key not in defaults:
            raise ConfigError(
                f"unknown experiment argument {key!r}; valid: {', '.join(sorted(defaults))}"
            )
        if not sep:
            if not isinstance(defaults[key], bool):
                raise ConfigError(f"experiment argument {key!r} needs a value ({key}=...)")
            out[key] = True
        else:
            out[key] = _parse_value(text.strip(), defaults[key], f"experiment argument {key!r}")
    return ml_collections.ConfigDict(out)


def experiment_names() -> list[str]:
    """Names of the experiment files under `experiments/` (not sweeps or helpers)."""
    return sorted(
        m.name
        for m in pkgutil.iter_modules(importlib.import_module(EXPERIMENTS).__path__)
        if not m.ispkg and not m.name.startswith("_")
    )


def _is_path(name_or_path: str) -> bool:
    return name_or_path.endswith(".py") or "/" in name_or_path or os.sep in name_or_path


def experiment_name(name_or_path: str) -> str:
    """The experiment's name: itself, or the file's stem for a path (`runs/<name>` is its run)."""
    return pathlib.Path(name_or_path).stem if _is_path(name_or_path) else name_or_path


def run_folder(name_or_path: str) -> str:
    """The default run folder of an experiment: runs/<name>."""
    return os.path.join("runs", experiment_name(name_or_path))


def _unknown(what: str) -> ConfigError:
    return ConfigError(
        f"{what}; valid: {', '.join(experiment_names())} (or the path of an experiment file)"
    )


def _module_from_file(path: pathlib.Path) -> types.ModuleType:
    """An experiment file outside experiments/, executed once under a private module name."""
    path = path.resolve()
    digest = hashlib.sha256(str(path).encode()).hexdigest()[:12]
    name = f"_slapjax_experiment_{path.stem}_{digest}"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # before running it, as an import does (dataclasses need it)
        try:
            spec.loader.exec_module(module)
        except BaseException as e:
            del sys.modules[name]
            if isinstance(e, (SyntaxError, ImportError)):
                raise ConfigError(f"experiment file {str(path)!r} cannot be loaded: {e}") from e
            raise
    return sys.modules[name]


def experiment_module(name_or_path: str) -> types.ModuleType:
    """The module of an experiment: `experiments/<name>.py` by name, or any file by its path.

    The one place that reaches the experiments layer from slapjax (tests/test_layers.py holds
    every other module to it). A path into experiments/ is the same module as its name (so an
    experiment and its variants see one module); any other file is loaded from where it is,
    and may import `experiments` itself (`from experiments import base`). A name that is not
    an experiment, or a path that is not a file, raises ConfigError listing the known ones.
    """
    if not _is_path(name_or_path):
        if name_or_path not in experiment_names():
            raise _unknown(f"unknown experiment {name_or_path!r}")
        return importlib.import_module(f"{EXPERIMENTS}.{name_or_path}")
    path = pathlib.Path(name_or_path)
    if not path.is_file():
        raise _unknown(f"experiment file {name_or_path!r} does not exist")
    if path.suffix != ".py":
        raise _unknown(f"experiment file {name_or_path!r} is not a .py file")
    package = pathlib.Path(importlib.import_module(EXPERIMENTS).__file__).parent
    if path.resolve().parent == package.resolve() and path.stem in experiment_names():
        return importlib.import_module(f"{EXPERIMENTS}.{path.stem}")
    return _module_from_file(path)


def load_experiment(
    name_or_path: str, arg: str | None = None, overrides: Iterable[str] = ()
) -> ml_collections.ConfigDict:
    """`get_config(arg)` of the experiment (see `experiment_module`), then `overrides`, locked."""
    module = experiment_module(name_or_path)
    where = getattr(module, "__file__", name_or_path)
    if not callable(getattr(module, "get_config", None)):
        raise ConfigError(f"experiment file {where}: defines no get_config(arg)")
    config = module.get_config(arg)
    if not isinstance(config, ml_collections.ConfigDict):
        raise ConfigError(f"experiment file {where}: get_config must return a ConfigDict")
    apply_overrides(config, overrides)
    validate(config)
    config.lock()
    return config


def _count(minimum: int):
    def check(v):
        return isinstance(v, int) and not isinstance(v, bool) and v >= minimum

    return check, f"an int >= {minimum}"


def _real(test, what: str):
    def check(v):
        real = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        return real and test(v)

    return check, what


# What each number of an experiment must be, where the experiment has the field. Checked when
# the config is loaded, so a zero batch or interval fails at once rather than after compiling.
NUMBERS = {
    "train.epochs": _count(1),
    "train.steps": _count(1),
    "train.batch_size": _count(1),
    "train.log_every": _count(1),
    "train.checkpoint_every": _count(1),
    "train.keep_checkpoints": _count(1),
    "train.eval_every": _count(0),  # 0: only at the end
    "train.eval_batches": _count(0),  # 0: the whole held-out set
    "train.warmup_steps": _count(0),
    "train.lr": _real(lambda v: v > 0, "a number > 0"),
    "train.weight_decay": _real(lambda v: v >= 0, "a number >= 0"),
    "optim.lr": _real(lambda v: v > 0, "a number > 0"),
    "optim.vision_lr_mult": _real(lambda v: v >= 0, "a number >= 0"),
    "optim.weight_decay": _real(lambda v: v >= 0, "a number >= 0"),
    "optim.b1": _real(lambda v: 0 <= v < 1, "a number in [0, 1)"),
    "optim.b2": _real(lambda v: 0 <= v < 1, "a number in [0, 1)"),
    "optim.grad_clip": _real(lambda v: v >= 0, "a number >= 0 (0: no clipping)"),
    "optim.warmup_fraction": _real(lambda v: 0 <= v <= 1, "a number in [0, 1]"),
    "model.head_width": _count(1),
    "model.head_depth": _count(2),
    "model.sigma_min": _real(lambda v: v > 0, "a number > 0"),
    "model.modes": (
        _count(1)[0],
        "an int >= 1 (mixture components per task region; 1 = the paper's single Gaussian)",
    ),
    "model.mode_assignment": _real(
        lambda v: v >= 0, "a number >= 0 (the assignment term's weight beside MW2; 0: MW2 alone)"
    ),
    "model.mode_assignment_single": _real(
        lambda v: v >= 0, "a number >= 0 (the assignment term's share on one-mode pairs)"
    ),
    "model.heading_weight": _real(
        lambda v: v >= 0, "a number >= 0 (the von Mises NLL weight beside the region loss)"
    ),
    "model.heading": (lambda v: isinstance(v, bool), "True or False"),
    "data.worker_count": _count(0),
    "train.accum_steps": _count(1),
    "mesh.data": (lambda v: v == -1 or _count(1)[0](v), "-1 or an int >= 1"),
    "mesh.fsdp": (lambda v: v == -1 or _count(1)[0](v), "-1 or an int >= 1"),
    "mesh.min_shard_bytes": _count(0),
    "model.dtype": (lambda v: v in ("auto", "float32", "bfloat16"), "auto, float32 or bfloat16"),
    "model.remat": (lambda v: v in ("none", "full", "dots"), "none, full or dots"),
    "model.scan_layers": (lambda v: isinstance(v, bool), "True or False"),
    "augment.crop_min_scale": _real(lambda v: 0 < v <= 1, "a number in (0, 1] (crop area)"),
    "augment.color_strength": _real(lambda v: 0 <= v < 1, "a number in [0, 1)"),
    "augment.roll_degrees": _real(lambda v: 0 <= v <= 45, "a number of degrees in [0, 45]"),
}


def validate(config: ml_collections.ConfigDict) -> None:
    """ConfigError naming the first field of NUMBERS that `config` has and that is out of range."""
    for path, (check, what) in NUMBERS.items():
        node = config
        for key in path.split("."):
            node = node.get(key) if isinstance(node, ml_collections.ConfigDict) else None
        if node is not None and not check(node):
            raise ConfigError(f"config field {path!r} must be {what}, got {node!r}")


def _fields(node, prefix="") -> list[str]:
    out = []
    for key, value in node.items():
        path = f"{prefix}{key}"
        out.extend(
            _fields(value, path + ".") if isinstance(value, ml_collections.ConfigDict) else [path]
        )
    return out


def apply_overrides(config: ml_collections.ConfigDict, overrides: Iterable[str]) -> None:
    """Applies `["train.lr=1e-3", ...]` in place, typed by the current values."""
    for item in overrides:
        path, sep, text = item.partition("=")
        if not sep:
            raise ConfigError(f"override {item!r} must look like field.path=value")
        keys = path.strip().split(".")
        node = config
        for i, key in enumerate(keys):
            if not isinstance(node, ml_collections.ConfigDict) or key not in node:
                where = ".".join(keys[:i]) or "the config"
                valid = sorted(node.keys()) if isinstance(node, ml_collections.ConfigDict) else []
                raise ConfigError(
                    f"unknown config field {path!r}: {where} has no {key!r}; "
                    f"valid: {', '.join(valid)}"
                )
            if i < len(keys) - 1:
                node = node[key]
        current = node[keys[-1]]
        if isinstance(current, ml_collections.ConfigDict):
            raise ConfigError(
                f"config field {path!r} is a group; set one of: "
                f"{', '.join(_fields(current, path + '.'))}"
            )
        value = _parse_value(text.strip(), current, f"config field {path!r}")
        with node.unlocked():
            # ConfigDict refuses type changes for None -> value; rebuild the field.
            if current is None:
                del node[keys[-1]]
            node[keys[-1]] = value


def to_dict(config: ml_collections.ConfigDict) -> dict:
    """Plain, JSON-friendly nested dict of a config."""
    return config.to_dict()
