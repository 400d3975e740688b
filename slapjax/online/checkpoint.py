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


class CheckpointError(ValueError):
    """The adapter checkpoint cannot be used; the one-line message names the file."""


# What `meta` must hold, with the type each field is read as.
_META = {
    "format": int,
    "step": int,
    "requests": int,
    "version": int,
    "tasks_seen": int,
    "stream_time": (int, float),
    "replay_position": int,
    "observed": int,
    "frames": int,
    "update_seconds": list,
    "regions": dict,
    "tasks": list,
}


def read(path) -> tuple[dict, dict]:
    """(arrays, meta) of the checkpoint `path`, checked for the fields `restore` reads.

    CheckpointError naming the file for every damaged form: missing, empty, truncated,
    random bytes (np.load would try them as a pickle: refused), another .npz, missing or
    malformed fields.
    """
    path = os.fspath(path)

    def bad(why: str) -> CheckpointError:
        return CheckpointError(f"{path}: not a usable adapter checkpoint ({why})")

    try:
        size = os.path.getsize(path)
    except OSError as e:
        raise bad(e.strerror or type(e).__name__) from None
    if size == 0:
        raise bad("empty file")
    try:
        with np.load(path, allow_pickle=False) as z:
            if not hasattr(z, "files"):  # a bare .npy array, not an archive
                raise bad("a single array, not an .npz archive")
            arrays = {k: z[k] for k in z.files}
    except CheckpointError:
        raise
    except Exception as e:  # zipfile.BadZipFile, EOFError, ValueError (pickle), OSError...
        first = (str(e).splitlines() or [""])[0][:200]
        raise bad(f"{type(e).__name__}: {first}" if first else type(e).__name__) from None
    if "meta" not in arrays:
        raise bad(f"no 'meta' array; it holds {sorted(arrays)[:8]}")
    try:
        meta = json.loads(arrays.pop("meta").tobytes().decode())
    except (ValueError, UnicodeDecodeError) as e:
        raise bad(f"meta is not JSON: {e}") from None
    if not isinstance(meta, dict):
        raise bad("meta is not a JSON object")
    if meta.get("format") != FORMAT:
        raise bad(f"format {meta.get('format')!r}, this slapjax reads {FORMAT}")
    for field, kind in _META.items():
        if not isinstance(meta.get(field), kind) or isinstance(meta.get(field), bool):
            raise bad(f"meta field {field!r} missing or not {getattr(kind, '__name__', kind)}")
    if "text_stream" not in arrays:
        raise bad("no 'text_stream' array")
    for key in (f"frame_{k}" for k in _FRAME_KEYS):
        if key in arrays and len(arrays[key]) != meta["frames"]:
            raise bad(f"{key} holds {len(arrays[key])} frames, meta says {meta['frames']}")
    if meta["frames"] and not all(f"frame_{k}" in arrays for k in ("index", "time_s", "yaw")):
        raise bad(f"meta says {meta['frames']} frames, the frame arrays are missing")
    return arrays, meta


def restore(adapter: Adapter, path) -> dict:
    """Loads `path` into a fresh `adapter` of the same run and config; returns its meta.

    CheckpointError (a ValueError) naming the file when it is not an adapter checkpoint
    (see `read`) or does not fit this adapter; the adapter is then unchanged.
    """
    adapter.wait()
    arrays, meta = read(path)
    if arrays["text_stream"].shape != np.shape(adapter._text_stream):
        raise CheckpointError(
            f"{path}: text_stream has shape {arrays['text_stream'].shape}, the adapter's "
            f"{np.shape(adapter._text_stream)} (another run or config?)"
        )

    def tree(name, template):
        leaves, treedef = jax.tree.flatten(template)
        loaded = [arrays.get(f"{name}_{i}") for i in range(len(leaves))]
        count = sum(1 for k in arrays if k.startswith(f"{name}_"))
        if count != len(leaves):
            raise CheckpointError(
                f"{path}: {count} {name} arrays, the adapter has {len(leaves)} "
                "(another run or config?)"
            )
        for i, (old, new) in enumerate(zip(leaves, loaded, strict=True)):
            if new is None or np.shape(old) != new.shape:
                raise CheckpointError(
                    f"{path}: {name} leaf {i} has shape {None if new is None else new.shape}, "
                    f"the adapter's has {np.shape(old)} (another run or config?)"
                )
        return jax.tree.unflatten(treedef, [jax.numpy.asarray(v) for v in loaded])

    # Both trees checked before either is set: a refused checkpoint leaves the adapter as it was.
    trainable, opt_state = tree("param", adapter._trainable), tree("opt", adapter._opt_state)
    adapter._trainable, adapter._opt_state = trainable, opt_state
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
