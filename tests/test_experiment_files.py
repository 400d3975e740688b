"""Experiments found by name or by the path of their file (`--exp experiments/smoke.py`)."""

import pathlib
import textwrap

import pytest

from slapjax import config as cfg
from slapjax import train

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_a_path_into_experiments_is_the_named_experiment(monkeypatch):
    import experiments.smoke as smoke

    monkeypatch.chdir(ROOT)
    for path in ("experiments/smoke.py", str(ROOT / "experiments" / "smoke.py")):
        assert cfg.experiment_module(path) is smoke
        assert cfg.experiment_name(path) == "smoke" and cfg.run_folder(path) == "runs/smoke"
        got = cfg.load_experiment(path, "epochs=2", ["train.batch_size=4"])
        want = cfg.load_experiment("smoke", "epochs=2", ["train.batch_size=4"])
        assert got.to_dict() == want.to_dict() and got.train.epochs == 2
    assert cfg.run_folder("smoke") == "runs/smoke"


def test_a_file_elsewhere_is_an_experiment_that_may_import_experiments(tmp_path):
    path = tmp_path / "my_exp.py"
    path.write_text(
        textwrap.dedent(
            """
            import dataclasses

            from experiments import smoke
            from slapjax.config import parse_arg


            @dataclasses.dataclass
            class Knob:  # needs the module in sys.modules while it runs, as an import gives
                width: int = 48


            def get_config(arg=None):
                arg = parse_arg(arg, width=Knob().width)
                c = smoke.get_config(None)
                c.model.head_width = arg.width
                return c
            """
        )
    )
    config = cfg.load_experiment(str(path), "width=40", ["train.epochs=3"])
    assert config.model.head_width == 40 and config.train.epochs == 3
    assert config.clip.preset == "tiny"  # the rest is smoke's
    assert cfg.experiment_module(str(path)) is cfg.experiment_module(str(path))  # loaded once
    assert cfg.run_folder(str(path)) == "runs/my_exp"


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda d: "nope", r"^unknown experiment 'nope'; valid: .*\bsmoke\b.* \(or the path "),
        (
            lambda d: "experiments/nope.py",
            r"^experiment file 'experiments/nope.py' does not exist; valid: .*\bsmoke\b",
        ),
        (
            lambda d: _write(d / "notes.txt", "x = 1\n"),
            r"^experiment file '.*notes.txt' is not a \.py file; valid: .*\bsmoke\b",
        ),
        (
            lambda d: _write(d / "broken.py", "def get_config(arg=None:\n    pass\n"),
            r"^experiment file '.*broken.py' cannot be loaded: .*line 1",
        ),
        (
            lambda d: _write(d / "absent_import.py", "import no_such_module_here\n"),
            r"^experiment file '.*absent_import.py' cannot be loaded: No module named "
            r"'no_such_module_here'",
        ),
        (
            lambda d: _write(d / "empty.py", "X = 1\n"),
            r"^experiment file .*empty.py: defines no get_config\(arg\)",
        ),
    ],
)
def test_bad_names_and_files_fail_in_one_line_naming_them(tmp_path, make, message):
    with pytest.raises(cfg.ConfigError, match=message) as error:
        cfg.load_experiment(make(tmp_path))
    assert "\n" not in str(error.value)


def _write(path, text):
    path.write_text(text)
    return str(path)


def _fake_training(monkeypatch):
    import experiments.smoke as smoke

    calls = []
    monkeypatch.setattr(train, "maybe_initialize_distributed", lambda: None)
    monkeypatch.setattr(smoke, "prepare", lambda config: calls.append(("prepare",)))
    monkeypatch.setattr(
        train, "train_and_evaluate", lambda c, w: calls.append(("train", c, w)) or {"loss": 1.0}
    )
    return calls


def test_train_takes_an_experiment_file(monkeypatch, tmp_path, capsys):
    calls = _fake_training(monkeypatch)
    monkeypatch.chdir(tmp_path)  # the default run folder, runs/smoke, lands here
    smoke_file = str(ROOT / "experiments" / "smoke.py")
    assert train.main(["--exp", smoke_file, "--set", "train.batch_size=4"]) == 0
    (prepared,), (_, config, workdir) = calls
    assert workdir == "runs/smoke" and config.train.batch_size == 4
    assert config.to_dict() == cfg.load_experiment("smoke", None, ["train.batch_size=4"]).to_dict()
    assert "run folder: runs/smoke" in capsys.readouterr().out


def test_train_refuses_an_unknown_experiment_in_one_line(monkeypatch, tmp_path, capsys):
    calls = _fake_training(monkeypatch)
    monkeypatch.chdir(tmp_path)
    for exp in ("experiments/smokey.py", "smokey"):
        assert train.main(["--exp", exp]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"'{exp}'" in err and "smoke, synthetic" in err, err
    assert calls == [] and not (tmp_path / "runs").exists()
