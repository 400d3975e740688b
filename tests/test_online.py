"""Online adaptation (issue 17): the stream's regions, atomic swaps, determinism, resume.

One fixture: the generated Ego-Exo4D takes of tests/egoexo_fixture.py (two takes of one
kitchen, with the reader's traps), prepared and built at 32 px, and a run folder of a random
tiny model (the `smoke` recipe) reading them. Each take is then streamed back
(`data_pipeline.stream`) into `slapjax.online.Adapter`s of that run.
"""

import json
import os
import threading
import time
import types

import jax
import numpy as np
import pytest
from online_fixture import MIN_STILL, SIZE, STRIDE, TAKES, small

from slapjax import config as cfg
from slapjax.evaluators import online as online_section
from slapjax.online import Adapter, AdapterConfig, TaskEvent, checkpoint, events
from slapjax.online.stills import StillRule, TaskRegions
from slapjax.run import Run


@pytest.fixture
def world(online_world):
    return online_world


def scene(world, take) -> dict:
    path = world["prepared"] / "scenes" / take / "scene.json"
    return json.loads(path.read_text())


@pytest.mark.parametrize("take", TAKES)
def test_regions_fitted_from_the_stream_equal_prepares(world, take):
    regions = TaskRegions(StillRule(min_still_frames=MIN_STILL, frame_stride=STRIDE))
    frames = []
    for obs in world["streams"][take]:
        if isinstance(obs, events.Frame):
            still = regions.add_pose(obs.time_s, obs.position, obs.speed)
            if still and obs.index % STRIDE == 0:
                assert obs.image is not None and obs.image.shape == (SIZE, SIZE, 3)
                frames.append(obs.index)
        elif isinstance(obs, TaskEvent):
            (regions.start if obs.kind == "start" else regions.end)(obs.task_id, obs.time_s)
    s = scene(world, take)
    assert frames == [f["index"] for f in s["frames"]]  # the same kept frames
    assert s["tasks"], "the fixture has kept tasks"
    for task in s["tasks"]:
        region = regions.fit(task["id"])
        assert region is not None, task["id"]
        np.testing.assert_allclose(region.mean, task["mean"], rtol=0, atol=1e-12)
        assert abs(region.sigma - task["sigma"]) < 1e-12
        assert regions.still_count(task["id"]) == task["num_still_frames"]
    for task in s["dropped_tasks"]:  # too few still frames (or none in the video)
        assert regions.fit(task["id"]) is None, task


def test_a_region_uses_only_the_poses_seen_so_far(world):
    """Before its last segment ends, a two-segment task's region is that of the first one."""
    take = TAKES[0]
    by_task: dict[str, int] = {}
    for obs in world["streams"][take]:
        if isinstance(obs, TaskEvent) and obs.kind == "end":
            by_task[obs.task_id] = by_task.get(obs.task_id, 0) + 1
    twice = [t for t, n in by_task.items() if n > 1]
    assert twice, "the fixture has a task done twice (task 101)"
    regions = TaskRegions(StillRule(min_still_frames=1, frame_stride=STRIDE))
    fits = []
    for obs in world["streams"][take]:
        if isinstance(obs, events.Frame):
            regions.add_pose(obs.time_s, obs.position, obs.speed)
        elif isinstance(obs, TaskEvent) and obs.task_id == twice[0]:
            (regions.start if obs.kind == "start" else regions.end)(obs.task_id, obs.time_s)
            if obs.kind == "end":
                fits.append(regions.fit(obs.task_id))
    assert np.linalg.norm(fits[0].mean - fits[1].mean) > 0.05  # two spots, pooled at the end


def feed(adapter, observations):
    for obs in observations:
        adapter.observe(obs)
    adapter.wait()


def leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def test_an_adapter_learns_the_stream_and_answers_any_time(world):
    with Adapter(world["run"], small()) as adapter:
        image = next(
            o.image for o in world["streams"][TAKES[0]] if getattr(o, "image", None) is not None
        )
        before = adapter.predict(image, ["wash the dishes"])
        feed(adapter, world["streams"][TAKES[0]])
        after = adapter.predict(image, ["wash the dishes"])
        fitted = {t.task_id for t in adapter.fitted()}
    kept = {t["id"] for t in scene(world, TAKES[0])["tasks"]}
    assert fitted == kept
    ends = sum(
        1 for o in world["streams"][TAKES[0]] if isinstance(o, TaskEvent) and o.kind == "end"
    )
    assert 1 <= adapter.published.version <= ends + 1
    assert not np.allclose(before[0], after[0])
    assert all(s < 30 for s in adapter.update_seconds)


def test_a_stalled_update_never_shows_mixed_parameters(world):
    """Predictions while an update is held before its swap come from the old parameters,
    and after it from the new ones: each answer equals one version's answer exactly."""
    run = world["run"]
    stream = world["streams"][TAKES[0]]
    image = next(o.image for o in stream if getattr(o, "image", None) is not None)
    texts = ["wash the dishes", "turn on the stove"]
    adapter = Adapter(run, small(final_steps=0))
    versions = {0: run.params}
    adapter.on_update = lambda published, info: versions.__setitem__(
        published.version, published.params
    )
    stall = threading.Event()
    adapter._stall = stall
    answers = []
    stop = threading.Event()

    def ask():
        while not stop.is_set():
            answers.append(adapter.predict_versioned(image, texts))

    asker = threading.Thread(target=ask)
    asker.start()
    try:
        for obs in stream:
            adapter.observe(obs)
            if adapter.updating:
                break  # the first update is queued and will stall before its swap
        time.sleep(0.5)  # it has computed its parameters by now and waits
        t0 = time.perf_counter()
        mu, sigma, version = adapter.predict_versioned(image, texts)
        assert time.perf_counter() - t0 < 5.0  # did not wait for the update
        assert version == 0
        stall.set()
        adapter.wait()
        deadline = time.perf_counter() + 10
        while not any(v == 1 for *_, v in answers[-3:]) and time.perf_counter() < deadline:
            time.sleep(0.01)  # answers from the new parameters
    finally:
        stall.set()
        stop.set()
        asker.join()
        adapter.close()
    assert adapter.published.version == 1
    reference = {
        v: Run(run.config, run.clip_config, params).predict(image, texts)
        for v, params in versions.items()
    }
    assert not np.array_equal(reference[0][0], reference[1][0])
    seen = set()
    for mu, sigma, version in answers:
        np.testing.assert_array_equal(mu, reference[version][0])
        np.testing.assert_array_equal(sigma, reference[version][1])
        seen.add(version)
    assert seen == {0, 1}, seen


def test_final_parameters_are_deterministic_for_a_seed(world):
    stream = world["streams"][TAKES[1]]
    finals = []
    for seed in (0, 0, 1):
        with Adapter(world["run"], small(seed=seed)) as adapter:
            feed(adapter, stream)
            finals.append(leaves(adapter.trainable_params()))
    for a, b in zip(finals[0], finals[1], strict=True):
        np.testing.assert_array_equal(a, b)
    assert any(not np.array_equal(a, c) for a, c in zip(finals[0], finals[2], strict=True))


def test_checkpoint_and_resume_equal_an_uninterrupted_stream(world, tmp_path):
    stream = world["streams"][TAKES[0]]
    ends = [i for i, o in enumerate(stream) if isinstance(o, TaskEvent) and o.kind == "end"]
    cut = ends[len(ends) // 2] + 1  # after some updates, before others
    with Adapter(world["run"], small()) as whole:
        feed(whole, stream)
    path = tmp_path / "adapter.npz"
    with Adapter(world["run"], small()) as first:
        feed(first, stream[:cut])
        assert first.published.version >= 1
        checkpoint.save(first, path)
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".tmp-")]
    with Adapter(world["run"], small()) as resumed:
        meta = checkpoint.restore(resumed, path)
        assert meta["observed"] == resumed.observed == cut
        feed(resumed, stream[resumed.observed :])
        for a, b in zip(
            leaves(whole.trainable_params()), leaves(resumed.trainable_params()), strict=True
        ):
            np.testing.assert_array_equal(a, b)
        assert resumed.replay.position == whole.replay.position
        assert resumed.published.version == whole.published.version
        assert [t.task_id for t in resumed.fitted()] == [t.task_id for t in whole.fitted()]
        x, y = resumed.regions.state(), whole.regions.state()
        assert x == y


def test_a_checkpoint_of_another_config_is_refused(world, tmp_path):
    path = tmp_path / "adapter.npz"
    with Adapter(world["run"], small()) as adapter:
        checkpoint.save(adapter, path)
    with Adapter(world["run"], small(train_vision=True)) as other:
        with pytest.raises(ValueError, match="adapter.npz"):
            checkpoint.restore(other, path)
    (tmp_path / "bad.npz").write_bytes(b"not a checkpoint")
    with Adapter(world["run"], small()) as adapter:
        with pytest.raises(ValueError, match="bad.npz"):
            checkpoint.restore(adapter, tmp_path / "bad.npz")


def test_budgets_out_of_range_are_named():
    with pytest.raises(ValueError, match="online.replay_fraction"):
        AdapterConfig(replay_fraction=1.5).check()
    with pytest.raises(ValueError, match="online.steps_per_update"):
        AdapterConfig.from_dict({"steps_per_update": 0})
    with pytest.raises(ValueError, match="unknown fields"):
        AdapterConfig.from_dict({"step_per_update": 3})
    config = cfg.load_experiment("online", "steps=7,replay=0.5")
    assert AdapterConfig.from_dict(config.online).steps_per_update == 7
    # The dataclass's defaults are the experiment's.
    assert AdapterConfig.from_dict(cfg.load_experiment("online", None).online) == AdapterConfig()


def test_adapt_command_writes_adapt_json_and_plots(world, tmp_path):
    from experiments.orchestrate import adapt
    from slapjax.__main__ import main as slapjax_main

    out = tmp_path / "adapt" / TAKES[0]
    args = ["adapt", "--workdir", world["run"].workdir, "--take", TAKES[0], "--speed", "max"]
    args += ["--out", str(out), "--root", str(world["raw"])]
    args += ["--arg", "steps=3,final_steps=2,batch=4,replay_size=16"]
    args += [
        "--set",
        f"online.min_still_frames={MIN_STILL}",
        "--set",
        f"online.frame_stride={STRIDE}",
    ]
    assert slapjax_main(args) == 0
    summary = json.loads((out / adapt.ADAPT_JSON).read_text())
    final = summary["final"]
    for key in (
        "unseen_dF",
        "base_unseen_dF",
        "trained_kitchens_dF_before",
        "trained_kitchens_dF_after",
    ):
        assert key in final
    assert final["updates"] == summary["curve"][-1]["version"] >= 1
    assert summary["update_seconds"]["p50"] is not None and summary["predict_ms_all"]["n"] > 0
    assert {"p50", "p99"} <= set(summary["predict_ms"])
    unseen = set(summary["unseen_tasks"])
    assert unseen and not unseen & {t["task_id"] for t in summary["tasks_fitted"]}
    assert [c["version"] for c in summary["curve"]] == list(range(final["updates"] + 1))
    for name in summary["plots"].values():
        assert (out / name).stat().st_size > 1000
    assert (out / adapt.STATE).exists()
    # The report's section reads it and sets it beside Table III (here: no fine-tuning runs).
    ctx = types.SimpleNamespace(workdir=str(tmp_path), say=lambda msg: None)
    report = {"finetune": {}}
    report.update(online_section.compute(ctx, report))
    entry = report["online"][TAKES[0]]
    assert entry["final"] == final and entry["finetune_head_dF"] is None
    report["plots"] = online_section.plot(ctx, report)
    assert (tmp_path / online_section.PLOT).stat().st_size > 1000
    text = "\n".join(online_section.markdown(report))
    assert f"({TAKES[0]})" in text and "online.png" in text
    assert "No streamed" in "\n".join(online_section.markdown({"online": {}}))
    with pytest.raises(SystemExit):  # a bad speed is refused by the parser
        adapt.main(["--workdir", "x", "--take", "y", "--speed", "0"])
    assert adapt.main(["--workdir", str(tmp_path / "none"), "--take", TAKES[0]]) == 2


def test_adapt_resumes_mid_stream_from_its_periodic_checkpoint(world, tmp_path, monkeypatch):
    """A stream cut after a periodic checkpoint and resumed ends where an uninterrupted one does."""
    from experiments.orchestrate import adapt

    kwargs = dict(
        speed=None,
        root=str(world["raw"]),
        arg="steps=3,final_steps=2,batch=4,replay_size=16",
        overrides=[f"online.min_still_frames={MIN_STILL}", f"online.frame_stride={STRIDE}"],
        checkpoint_every=2.0,
        progress=False,
    )
    whole = adapt.adapt(world["run"].workdir, TAKES[0], out=str(tmp_path / "whole"), **kwargs)

    import data_pipeline.stream as stream_module

    real_stream = stream_module.take_stream

    def cut_stream(*args, **kw):
        for obs in real_stream(*args, **kw):
            if getattr(obs, "time_s", 0.0) > 5.0:
                raise KeyboardInterrupt  # the robot restarts here
            yield obs

    monkeypatch.setattr(stream_module, "take_stream", cut_stream)
    out = tmp_path / "cut"
    with pytest.raises(KeyboardInterrupt):
        adapt.adapt(world["run"].workdir, TAKES[0], out=str(out), **kwargs)
    assert (out / adapt.STATE).exists() and not (out / adapt.ADAPT_JSON).exists()
    saved = json.loads((out / adapt.CURVE_PARTIAL).read_text())
    assert saved and saved[-1]["version"] < whole["final"]["updates"]
    monkeypatch.setattr(stream_module, "take_stream", real_stream)
    resumed = adapt.adapt(world["run"].workdir, TAKES[0], out=str(out), resume=True, **kwargs)
    assert resumed["final"] == whole["final"]
    assert [c["version"] for c in resumed["curve"]] == [c["version"] for c in whole["curve"]]
    for a, b in zip(resumed["curve"], whole["curve"], strict=True):
        assert a["unseen_dF"] == b["unseen_dF"] and a["tasks_seen"] == b["tasks_seen"]
    with pytest.raises(ValueError, match="--checkpoint-every"):
        adapt.adapt(world["run"].workdir, TAKES[0], **{**kwargs, "checkpoint_every": -1.0})
