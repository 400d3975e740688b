"""A run folder written before a config field existed resumes when the field keeps its meaning."""

from __future__ import annotations

import json

import pytest

from slapjax import checkpoints
from slapjax import config as cfg


def _old_config_json(tmp_path):
    config = cfg.load_experiment("smoke").to_dict()
    for field in ("scan_layers", "remat"):
        config["model"].pop(field)
    config["model"]["dtype"] = "float32"
    config["train"].pop("accum_steps")
    config.pop("mesh")
    config["data"]["velocity_threshold"] = 0.1  # a field removed since
    (tmp_path / checkpoints.CONFIG).write_text(json.dumps(json.loads(json.dumps(config))))


def test_fields_added_since_at_their_implied_values_are_not_changes(tmp_path):
    _old_config_json(tmp_path)
    assert checkpoints.config_changes(cfg.load_experiment("smoke"), tmp_path) == {}


def test_a_new_field_set_to_something_else_is_still_refused(tmp_path):
    _old_config_json(tmp_path)
    config = cfg.load_experiment("smoke", None, ["train.accum_steps=2"])
    with pytest.raises(checkpoints.RunError, match="train.accum_steps"):
        checkpoints.config_changes(config, tmp_path)
