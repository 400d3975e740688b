"""The grain input pipeline: batches, selection, sharding, resumable state, evaluation."""

import json

import grain.python as grain
import numpy as np
import orbax.checkpoint as ocp
import pytest
import scene_fixture

from slapjax import input_pipeline as ip

ONE = dict(process_index=0, process_count=1)


@pytest.fixture(scope="module")
def meta(tfds_dir):
    return ip.example_metadata(tfds_dir)


def take(it, n):
    return [next(it) for _ in range(n)]


def test_batch_fields(tfds_dir):
    table = ip.load_task_table(tfds_dir)
    T, S, K = table["num_targets"], table["image_size"], table["num_modes"]
    batch = next(iter(ip.make_train_loader(tfds_dir, batch_size=4, seed=0, **ONE)))
    expected = {
        "image": (np.uint8, (4, S, S, 3)),
        "kitchen_index": (np.int32, (4,)),
        "take_index": (np.int32, (4,)),
        "frame_index": (np.int32, (4,)),
        "position": (np.float32, (4, 3)),
        "yaw": (np.float32, (4,)),
        "heldout": (np.bool_, (4,)),
        "target_mean": (np.float32, (4, T, 3)),
        "target_sigma": (np.float32, (4, T)),
        "task_index": (np.int32, (4, T)),
        "task_seen": (np.bool_, (4, T)),
        "task_mask": (np.bool_, (4, T)),
        "active_target": (np.int32, (4,)),
        "target_modes": (np.float32, (4, T, K, 5)),
        "target_mode_mask": (np.bool_, (4, T, K)),
        "example_index": (np.int32, (4,)),
        "valid": (np.bool_, (4,)),
    }
    assert {k: (v.dtype.type, v.shape) for k, v in batch.items()} == expected
    assert batch["valid"].all() and not batch["heldout"].any()


def test_one_epoch_shuffled_without_heldout(tfds_dir, meta):
    loader = ip.make_train_loader(tfds_dir, batch_size=8, seed=0, num_epochs=1, **ONE)
    got = np.concatenate([b["example_index"] for b in loader])
    train = np.flatnonzero(~meta["heldout"])
    assert len(got) == len(train) // 8 * 8  # remainder dropped
    assert len(set(got)) == len(got) and set(got) <= set(train)
    assert not np.all(np.diff(got) > 0)  # shuffled
    again = np.concatenate([b["example_index"] for b in loader])
    other = ip.make_train_loader(tfds_dir, batch_size=8, seed=1, num_epochs=1, **ONE)
    np.testing.assert_array_equal(again, got)
    assert not np.array_equal(np.concatenate([b["example_index"] for b in other]), got)


def test_state_round_trip_and_orbax(tfds_dir, tmp_path):
    loader = ip.make_train_loader(tfds_dir, batch_size=4, seed=5, heldout=None, **ONE)
    it = iter(loader)
    take(it, 13)  # past one epoch of 48 examples
    state = it.get_state()
    want = [b["example_index"] for b in take(it, 3)]
    resumed = iter(loader)
    resumed.set_state(state)
    for w, b in zip(want, take(resumed, 3), strict=True):
        np.testing.assert_array_equal(b["example_index"], w)
    # The same through an orbax CheckpointManager item, as the trainer saves it.
    it = iter(loader)
    take(it, 2)
    mgr = ocp.CheckpointManager(
        tmp_path / "ckpt",
        item_names=("data",),
        item_handlers={"data": grain.PyGrainCheckpointHandler()},
    )
    mgr.save(2, args=ocp.args.Composite(data=grain.PyGrainCheckpointSave(it)))
    mgr.wait_until_finished()
    want = next(it)["example_index"]
    restored = iter(loader)
    mgr.restore(2, args=ocp.args.Composite(data=grain.PyGrainCheckpointRestore(restored)))
    np.testing.assert_array_equal(next(restored)["example_index"], want)
    mgr.close()


def test_worker_processes_deliver_and_resume(tfds_dir, meta):
    # One child process (each costs seconds to start here). With several, each
    # batches its own records, so the order depends on worker_count and a state
    # only restores into a loader with the same worker_count.
    loader = ip.make_train_loader(
        tfds_dir, batch_size=4, seed=2, heldout=None, worker_count=1, **ONE
    )
    it = iter(loader)
    first = take(it, 3)
    state = it.get_state()
    rest = take(it, 3)
    del it
    got = np.concatenate([b["example_index"] for b in first + rest])
    assert len(set(got)) == len(got)  # 24 of 48: within one epoch
    for b in first:
        for i, frame, image in zip(b["example_index"], b["frame_index"], b["image"], strict=True):
            assert frame == meta["frame_index"][i]
            colour = scene_fixture.frame_colour(meta["take_name"][i], int(frame))
            np.testing.assert_allclose(image.reshape(-1, 3).mean(0), colour, atol=3)
    resumed = iter(loader)
    resumed.set_state(state)
    for w, b in zip(rest, take(resumed, 3), strict=True):
        np.testing.assert_array_equal(b["example_index"], w["example_index"])
    del resumed


def test_process_shards_are_disjoint_and_equal(tfds_dir):
    shards = [
        np.concatenate(
            [
                b["example_index"]
                for b in ip.make_train_loader(
                    tfds_dir,
                    batch_size=4,
                    seed=0,
                    num_epochs=1,
                    heldout=None,
                    process_index=p,
                    process_count=2,
                )
            ]
        )
        for p in range(2)
    ]
    assert len(shards[0]) == len(shards[1]) > 0
    assert not set(shards[0]) & set(shards[1])
    batch = next(
        iter(ip.make_train_loader(tfds_dir, batch_size=4, seed=0, process_index=1, process_count=2))
    )
    assert batch["image"].shape[0] == 2  # the global batch split over processes
    with pytest.raises(ValueError, match="multiple of the 2 JAX processes"):
        ip.make_train_loader(tfds_dir, batch_size=5, seed=0, process_index=0, process_count=2)


def test_selection_by_flags_kitchen_and_filter(tfds_dir, meta):
    table = ip.load_task_table(tfds_dir)
    kitchen = table["kitchens"][1]
    got = ip.select_examples(tfds_dir, heldout=True)
    np.testing.assert_array_equal(got, np.flatnonzero(meta["heldout"]))
    got = ip.select_examples(tfds_dir, kitchens=[kitchen])
    assert len(got) and set(meta["kitchen"][got]) == {kitchen}
    name = table["takes"][1]["take_name"]
    got = ip.select_examples(
        tfds_dir, heldout=False, example_filter=lambda e: e["take_name"] == name
    )
    np.testing.assert_array_equal(
        got, np.flatnonzero((meta["take_name"] == name) & ~meta["heldout"])
    )
    loader = ip.make_train_loader(
        tfds_dir, batch_size=2, seed=0, num_epochs=1, kitchens=[kitchen], **ONE
    )
    assert all((b["kitchen_index"] == 1).all() for b in loader)
    with pytest.raises(ValueError, match="unknown kitchens"):
        ip.select_examples(tfds_dir, kitchens=["nowhere/0"])


def test_eval_loader_ordered_and_padded(tfds_dir, meta):
    loader = ip.make_eval_loader(tfds_dir, batch_size=10, **ONE)
    batches = list(loader)
    idx = np.concatenate([b["example_index"] for b in batches])
    valid = np.concatenate([b["valid"] for b in batches])
    n = len(meta["heldout"])
    assert len(batches) == -(-n // 10)
    np.testing.assert_array_equal(idx[valid], np.arange(n))
    assert (idx[~valid] == -1).all() and valid[:n].all()
    last = batches[-1]
    assert not last["task_mask"][~last["valid"]].any()
    assert np.isfinite(last["target_sigma"]).all() and (last["target_sigma"] > 0).all()
    # Two processes: same number of batches each, together every example once.
    per = [
        list(
            ip.make_eval_loader(
                tfds_dir, batch_size=10, heldout=True, process_index=p, process_count=2
            )
        )
        for p in range(2)
    ]
    assert len(per[0]) == len(per[1])
    both = np.concatenate([b["example_index"][b["valid"]] for bs in per for b in bs])
    np.testing.assert_array_equal(np.sort(both), np.flatnonzero(meta["heldout"]))


def test_dataset_dir_resolution(tfds_dir, tmp_path):
    path = ip.dataset_dir(tfds_dir)
    assert ip.dataset_dir(path) == path
    assert path.name == "1.0.0" and (path / "tasks.json").is_file()
    assert json.loads((path / "tasks.json").read_text()) == ip.load_task_table(tfds_dir)
    with pytest.raises(FileNotFoundError, match="no TFDS dataset"):
        ip.dataset_dir(tmp_path)
