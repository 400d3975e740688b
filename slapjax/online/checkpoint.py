"""The adapter's state in one file, so a restarted robot resumes where it was.

    checkpoint.save(adapter, "runs/synthetic/adapt/synth_k10_0/adapter.npz")
    adapter = Adapter(run, config); checkpoint.restore(adapter, path)   # same run and config
    # then feed the stream from observation `adapter.observed` on

One `.npz`: the trained leaves and the optimizer state (in the tree order of a fresh
adapter of the same run and config), the kept frames, the stream tasks' text embeddings,
and as JSON: the update counters, the replay buffer's position, the still poses, every
task's segments and fitted region, the number of observations consumed. Written to a
temporary file beside the target and renamed over it (atomic); `save` first waits for the
queued updates, so the state is never taken half-way through one.
"""

from __future__ import annotations

import json
import os
import tempfile

import jax
import numpy as np

from slapjax import regions
from slapjax.checkpoints import merge_params
from slapjax.online.adapter import Adapter, Task

FORMAT = 1
_FRAME_KEYS = ("index", "time_s", "position", "yaw", "image_emb", "image")


def save(adapter: Adapter, path) -> None:
    adapter.wait()
    arrays = {}
    for name, tree in (("param", adapter._trainable), ("opt", adapter._opt_state)):
        for i, leaf in enumerate(jax.tree.leaves(tree)):
            arrays[f"{name}_{i}"] = np.asarray(leaf)
    frames = list(adapter.frames)
    for key in _FRAME_KEYS:
        values = [f[key] for f in frames]
        if values and values[0] is not None:
            arrays[f"frame_{key}"] = np.stack([np.asarray(v) for v in values])
    arrays["text_stream"] = adapter._text_stream
    meta = {
        "format": FORMAT,
        "run": adapter.run.workdir,
        "step": adapter._step,
        "requests": adapter._requests,
        "version": adapter.published.version,
        "tasks_seen": adapter.published.tasks_seen,
        "stream_time": adapter.published.stream_time,
        "replay_position": adapter.replay.position,
        "observed": adapter.observed,
        "take": adapter.take,
        "fps": adapter.fps,
        "frames": len(frames),
        "update_seconds": adapter.update_seconds,
        "regions": adapter.regions.state(),
        "tasks": [
            {
                "task_id": t.task_id,
                "text": t.text,
                "slot": t.slot,
                "region": t.region.to_json() if t.region is not None else None,
            }
            for t in adapter.tasks.values()
        ],
    }
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=".npz")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def restore(adapter: Adapter, path) -> dict:
    """Loads `path` into a fresh `adapter` of the same run and config; returns its meta.

    ValueError naming the file when it is not an adapter checkpoint or does not fit.
    """
    adapter.wait()
    try:
        with np.load(os.fspath(path)) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(arrays.pop("meta").tobytes().decode())
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"{path}: not a readable adapter checkpoint: {e}") from e
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: adapter checkpoint format {meta.get('format')!r}, need {FORMAT}")

    def tree(name, template):
        leaves, treedef = jax.tree.flatten(template)
        loaded = [arrays.get(f"{name}_{i}") for i in range(len(leaves))]
        count = sum(1 for k in arrays if k.startswith(f"{name}_"))
        if count != len(leaves):
            raise ValueError(
                f"{path}: {count} {name} arrays, the adapter has {len(leaves)} "
                "(another run or config?)"
            )
        for i, (old, new) in enumerate(zip(leaves, loaded, strict=True)):
            if new is None or np.shape(old) != new.shape:
                raise ValueError(
                    f"{path}: {name} leaf {i} has shape {None if new is None else new.shape}, "
                    f"the adapter's has {np.shape(old)} (another run or config?)"
                )
        return jax.tree.unflatten(treedef, [jax.numpy.asarray(v) for v in loaded])

    adapter._trainable = tree("param", adapter._trainable)
    adapter._opt_state = tree("opt", adapter._opt_state)
    adapter._step = int(meta["step"])
    adapter._requests = int(meta["requests"])
    adapter.replay.position = int(meta["replay_position"])
    adapter.observed = int(meta["observed"])
    adapter.take, adapter.fps = meta["take"], meta["fps"]
    adapter.update_seconds = list(meta["update_seconds"])
    adapter.regions.load(meta["regions"])
    adapter._text_stream[:] = arrays["text_stream"]
    adapter.tasks = {}
    for t in meta["tasks"]:
        region = t["region"]
        if region is not None:
            region = regions.Region(np.asarray(region["mean"], np.float64), float(region["sigma"]))
        adapter.tasks[t["task_id"]] = Task(t["task_id"], t["text"], int(t["slot"]), region)
    adapter.frames.clear()
    for i in range(int(meta["frames"])):
        frame = {}
        for key in _FRAME_KEYS:
            values = arrays.get(f"frame_{key}")
            frame[key] = None if values is None else values[i]
        frame["index"], frame["time_s"] = int(frame["index"]), float(frame["time_s"])
        frame["yaw"] = float(frame["yaw"])
        adapter.frames.append(frame)
    params = merge_params(adapter._trainable, adapter._frozen)
    adapter._published = type(adapter.published)(
        int(meta["version"]), params, int(meta["tasks_seen"]), float(meta["stream_time"])
    )
    return meta
