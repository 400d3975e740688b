"""What a run folder holds on disk, and reading it back.

(About 850 lines: the folder's layout, its integrity manifests, the resume rules and what a
failed save leaves are one contract, kept together.)

`python -m slapjax train` leaves in its workdir:

    config.json        the experiment's config (ml_collections, as JSON), written once
    config_history.jsonl  changes a resumed run was allowed to make to it (one JSON per line)
    clip_config.json   the CLIP architecture, as transformers' CLIPConfig dict
    checkpoints/<step>/params      trainable parameters (orbax, one folder per step)
    checkpoints/<step>/opt_state   optimizer state, data/  the input iterator's state
    checkpoints/<step>/slapjax_checksums.json  size and sha256 of every file of the step
    frozen/            the frozen parameters (orbax), written once: they never change

A run's full parameter tree is the step's trainable leaves merged over the
frozen ones. `restore` is the one reader of a trained run: `slapjax.run.Run` (evaluation,
export, the predictor, navigation) and fine-tuning's `init_from` go through it.
`Checkpointer` is the trainer's side: it verifies a run folder before any work,
makes it, restores the step a run resumes from, saves steps and seals them.

orbax records no checksum, so a flipped byte would load silently: each finished
step (and frozen/) carries a manifest of its files, checked before orbax reads
them. When the newest step is damaged `pick_step` says which file and falls
back to the newest intact step; a step written before manifests existed loads
"unverified". A step must also hold every item its reader needs (`verify`'s `items`): the
manifest only lists what was there when it was sealed.

One writer at a time: the `Checkpointer` holds the folder's lock (`slapjax.lock`, process 0
of a job) from before it reads the folder until it closes. A storage failure while saving (a
full disk, in orbax's wrapped form too) is one `files.StorageError` naming the step, and the
steps left unsealed are removed, so the next run resumes from the last sealed one.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
from flax import traverse_util

from slapjax import augment, files, model
from slapjax import clip as clip_lib
from slapjax import lock as lock_lib

CONFIG = "config.json"
CONFIG_HISTORY = "config_history.jsonl"
CLIP_CONFIG = "clip_config.json"
CHECKPOINTS = "checkpoints"
FROZEN = "frozen"
MANIFEST = "slapjax_checksums.json"
# Where the trainer moves a damaged step before it trains past it again.
SET_ASIDE = "checkpoints_corrupt"


class RunError(RuntimeError):
    """A run folder cannot be read (no config.json, no checkpoint); the message names it."""


class CheckpointCorrupt(RunError):
    """A checkpoint file is missing, truncated or changed; the message names the file."""


def _say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


# =============================================================================
# Checksums
# =============================================================================


def _sha256(path: Path, chunk: int = 1 << 22) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def write_manifest(folder) -> None:
    """Records the size and sha256 of every file under `folder` in folder/MANIFEST.

    Called once orbax has finished a step (the trainer waits for it first), so the
    manifest describes the files exactly as they were committed.
    """
    folder = Path(folder)
    entries = {}
    for path in sorted(p for p in folder.rglob("*") if p.is_file() and p.name != MANIFEST):
        entries[path.relative_to(folder).as_posix()] = {
            "size": path.stat().st_size,
            "sha256": _sha256(path),
        }
    manifest = {"format": "slapjax-checksums", "version": 1, "files": entries}
    files.atomic_write_json(folder / MANIFEST, manifest, indent=1)


# The items a step must hold, each with the file orbax writes last into it. The manifest lists
# only what was there when it was sealed: a step another writer saved half (two trainers on
# one folder) is sealed without opt_state/ and would pass on the manifest alone.
ITEM_FILES = {"params": "_METADATA", "opt_state": "_METADATA", "data": "metadata"}
TRAINER_ITEMS = ("params", "opt_state", "data")  # what the trainer saves and resumes from
READER_ITEMS = ("params",)  # what evaluation, export and fine-tuning read


def verify(folder, items: tuple[str, ...] = ()) -> bool:
    """True when every file of `folder` matches its manifest; False when it has none.

    Raises CheckpointCorrupt naming the first file that is missing, of another size, or
    whose sha256 differs, and (manifest or not) naming an item of `items` (e.g.
    TRAINER_ITEMS) that the step does not hold whole.
    """
    folder = Path(folder)
    for item in items:
        marker = folder / item / ITEM_FILES[item]
        if not marker.is_file():
            raise CheckpointCorrupt(
                f"{folder / item}: missing or incomplete (no {ITEM_FILES[item]}); a step holds "
                f"{', '.join(items)}"
            )
    path = folder / MANIFEST
    if not path.is_file():
        return False
    try:
        listed = json.loads(path.read_text())["files"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise CheckpointCorrupt(f"{path}: unreadable checksum manifest ({e})") from None
    for name, want in listed.items():
        file = folder / name
        if not file.is_file():
            raise CheckpointCorrupt(f"{file}: missing (listed in {MANIFEST})")
        size = file.stat().st_size
        if size != want["size"]:
            raise CheckpointCorrupt(
                f"{file}: truncated or changed ({size} bytes, {want['size']} when saved)"
            )
        if _sha256(file) != want["sha256"]:
            raise CheckpointCorrupt(f"{file}: corrupt (sha256 differs from when it was saved)")
    return True


# =============================================================================
# Steps
# =============================================================================


def step_dir(workdir, step: int) -> Path:
    return Path(workdir).absolute() / CHECKPOINTS / str(step)


def checkpoint_steps(workdir) -> list[int]:
    """The finished steps of a run, ascending (orbax's unfinished tmp folders are not)."""
    folder = Path(workdir).absolute() / CHECKPOINTS
    if not folder.is_dir():
        return []
    return sorted(int(p.name) for p in folder.iterdir() if p.name.isdigit() and p.is_dir())


def unverified(folders) -> str:
    """The one line saying that `folders` are read without checksums."""
    return (
        f"{', '.join(map(str, folders))}: no checksums (saved before slapjax recorded them, or "
        "stopped before the manifest was written): loading unverified"
    )


class Picked(NamedTuple):
    step: int
    skipped: list[int]  # newer steps found damaged, newest first
    verified: bool  # False: the step has no manifest


def pick_step(
    workdir,
    step: int | None = None,
    say: Callable[[str], None] = _say,
    *,
    items: tuple[str, ...] = READER_ITEMS,
    below: int | None = None,
    problems: tuple[str, ...] = (),
) -> Picked:
    """The step to read, checked against its manifest, and the newer damaged steps skipped.

    With `step`, that step or CheckpointCorrupt. Without, the newest intact step (older
    than `below`, when given): each damaged newer one is reported through `say` (one line
    naming the file), then which step is used instead. A step must hold every item of
    `items`. `problems`: lines about steps already found damaged (by reading them), said
    with the others. RunError when the run holds no checkpoint, or no intact one.
    """
    workdir = Path(workdir).absolute()
    steps = checkpoint_steps(workdir)
    if not steps and not problems:
        raise RunError(f"{workdir / CHECKPOINTS} holds no checkpoint")
    if step is not None:
        if step not in steps:
            have = ", ".join(map(str, steps))
            raise RunError(f"{workdir / CHECKPOINTS}: no step {step} (have {have})")
        return Picked(step, [], verify(step_dir(workdir, step), items))
    skipped, problems = [], list(problems)
    for candidate in reversed(steps):
        if below is not None and candidate >= below:
            continue
        try:
            verified = verify(step_dir(workdir, candidate), items)
        except CheckpointCorrupt as e:
            skipped.append(candidate)
            problems.append(f"step {candidate}: {e}")
            continue
        for problem in problems:
            say(f"skipping checkpoint {problem}")
        if problems:
            say(f"using checkpoint step {candidate}, the newest intact one")
        return Picked(candidate, skipped, verified)
    # One line, whatever the number of steps: every problem is in it.
    raise RunError(f"{workdir / CHECKPOINTS}: no intact checkpoint ({'; '.join(problems)})")


def set_aside(workdir, step: int) -> Path:
    """Moves a damaged step out of checkpoints/ (into SET_ASIDE/) so it can be saved again."""
    workdir = Path(workdir).absolute()
    target = workdir / SET_ASIDE / str(step)
    n = 1
    while target.exists():
        n += 1
        target = workdir / SET_ASIDE / f"{step}-{n}"
    target.parent.mkdir(exist_ok=True)
    os.replace(step_dir(workdir, step), target)
    return target


# =============================================================================
# Reading through orbax
# =============================================================================


def _drop_closed_loop_reports(previous):
    def hook(unraisable):
        error = unraisable.exc_value
        if isinstance(error, RuntimeError) and str(error) == "Event loop is closed":
            return
        previous(unraisable)

    hook.slapjax_closed_loop = True
    return hook


def quiet_closed_loop() -> None:
    """Drops the "Event loop is closed" reports TensorStore leaves after a failed read or
    write (see `reading`); installed once per process."""
    if not getattr(sys.unraisablehook, "slapjax_closed_loop", False):
        sys.unraisablehook = _drop_closed_loop_reports(sys.unraisablehook)


def read_failure(error: BaseException) -> str | None:
    """The line of an orbax/TensorStore error (or its causes) naming the file it failed on."""
    chain, seen = [], error
    while seen is not None and len(chain) < 10:
        chain.append(seen)
        seen = seen.__cause__ or seen.__context__
    for e in chain:
        for line in str(e).splitlines():
            if "Error reading" in line or "Error opening" in line:
                line = line.strip()
                return line if len(line) <= 300 else line[:297] + "..."
    return None


def read_error(folder, error: BaseException) -> str:
    """One line for a failure reading the checkpoint `folder`, naming the file where known."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    cause = read_failure(error) or (lines[0][:300] if lines else type(error).__name__)
    return f"{folder}: cannot read the checkpoint ({cause})"


@contextlib.contextmanager
def reading(folder, passthrough: tuple[type[BaseException], ...] = ()):
    """Turns an orbax/TensorStore failure while reading `folder` into one CheckpointCorrupt.

    Errors of the `passthrough` types that name no file (e.g. the trainer's "the tree does
    not match" ValueError) propagate unchanged. After a failed read TensorStore still
    completes the other reads of the batch, each into orbax's already closed event loop, and
    every one reports `RuntimeError: Event loop is closed` as an unraisable exception
    (hundreds of lines). They say nothing the raised error does not, so those reports, and
    only those, are dropped.
    """
    quiet_closed_loop()
    try:
        yield
    except RunError:
        raise
    except Exception as e:
        if isinstance(e, passthrough) and read_failure(e) is None:
            raise
        raise CheckpointCorrupt(read_error(folder, e)) from e


# =============================================================================
# The run folder
# =============================================================================


def _remove_partial(folder: Path, name: str) -> None:
    """Removes what orbax left of an unfinished save of `name` in `folder` (its tmp folders)."""
    if jax.process_index() != 0 or not folder.is_dir():
        return
    for path in folder.iterdir():
        if path.name.startswith(f"{name}.orbax-checkpoint-tmp"):
            shutil.rmtree(path, ignore_errors=True)


def save_frozen(workdir: str, frozen) -> None:
    """Writes the frozen parameters once; a run that resumes keeps the first copy.

    A storage failure is one StorageError naming frozen/, and leaves no frozen/ (nor orbax's
    temporary folder): the next run writes it again.
    """
    path = os.path.join(os.path.abspath(workdir), FROZEN)
    if frozen and not os.path.exists(path):
        try:
            with files.writing(path, "saving the frozen parameters"):
                with ocp.StandardCheckpointer() as ckptr:
                    ckptr.save(path, frozen)
                if jax.process_index() == 0:
                    write_manifest(path)
        except files.StorageError:
            _remove_partial(Path(path).parent, FROZEN)
            if jax.process_index() == 0:
                shutil.rmtree(path, ignore_errors=True)
            raise


def check_frozen(workdir) -> bool:
    """Verifies frozen/ against its manifest: False when it has none (CheckpointCorrupt when
    a file is damaged); True when it matches or there is no frozen/."""
    path = Path(workdir).absolute() / FROZEN
    return not path.exists() or verify(path)


def load_frozen(
    workdir: str, like=None, *, checked: bool = False, say: Callable[[str], None] = _say
):
    """The frozen parameters of a run ({} when every parameter trained), verified first
    unless the caller `checked` them already."""
    path = os.path.join(os.path.abspath(workdir), FROZEN)
    if not os.path.exists(path):
        return {}
    if not checked and not check_frozen(workdir):
        say(unverified([path]))
    with reading(path), ocp.StandardCheckpointer() as ckptr:
        return ckptr.restore(path, like) if like is not None else ckptr.restore(path)


def _read_config(workdir: str) -> dict:
    path = os.path.join(os.path.abspath(workdir), CONFIG)
    if not os.path.exists(path):
        raise RunError(f"{os.path.abspath(workdir)} is not a training run (no {CONFIG})")
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        raise RunError(f"{path}: unreadable ({e})") from None


def config_history(workdir) -> list[dict]:
    """The recorded changes of a resumed run: [{"time", "step", "changes"}], oldest first.

    `changes` maps a dotted field to {"old": ..., "new": ...}.
    """
    path = Path(workdir).absolute() / CONFIG_HISTORY
    if not path.is_file():
        return []
    try:
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except ValueError as e:
        raise RunError(f"{path}: unreadable ({e})") from None


def record_config_change(workdir, entry: dict) -> None:
    """Appends one entry to config_history.jsonl (rewritten whole, through a rename)."""
    path = Path(workdir).absolute() / CONFIG_HISTORY
    old = path.read_text() if path.is_file() else ""
    files.atomic_write_text(path, old + json.dumps(entry) + "\n")


def config_dict(workdir) -> dict:
    """config.json with every recorded change applied: the config the run trains with now."""
    config = _read_config(workdir)
    for entry in config_history(workdir):
        for field, change in entry["changes"].items():
            *groups, key = field.split(".")
            node = config
            for group in groups:
                node = node.setdefault(group, {})
            node[key] = change["new"]
    return config


def load_config(workdir: str) -> ml_collections.ConfigDict:
    """The run's config: config.json with the changes recorded on resume applied."""
    return ml_collections.ConfigDict(config_dict(workdir))


class Restored(NamedTuple):
    config: ml_collections.ConfigDict
    clip_config: clip_lib.ClipConfig  # computes in the run's `model.dtype`
    params: dict  # {"clip": ..., "head": ...} as numpy arrays
    step: int


def _on_this_device(path):
    """The saved tree at `path` as shapes and dtypes on this process's first device.

    Orbax restores an array onto the devices it was saved from unless told otherwise, and
    refuses when they are absent: a step trained on 8 GPUs or on several hosts read for
    evaluation or export on one machine. This target reads it whole onto one device.
    """
    with ocp.StandardCheckpointer() as ckptr:
        saved = ckptr.metadata(path).item_metadata
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    return jax.tree.map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=device), saved)


def restore(workdir: str, step: int | None = None, say: Callable[[str], None] = _say) -> Restored:
    """A trained run at `step` (default: the newest intact one); RunError names what is wrong.

    Damaged or unverified steps are reported through `say` (see `pick_step`).
    """
    workdir = os.path.abspath(workdir)
    config = load_config(workdir)
    step, _, verified = pick_step(workdir, step, say)
    without = [] if verified else [step_dir(workdir, step)]
    if not check_frozen(workdir):
        without.append(Path(workdir) / FROZEN)
    if without:
        say(unverified(without))
    frozen = load_frozen(workdir, checked=True)
    mngr = ocp.CheckpointManager(os.path.join(workdir, CHECKPOINTS))
    with reading(step_dir(workdir, step)):
        target = _on_this_device(step_dir(workdir, step) / "params")
        restored = mngr.restore(
            step, args=ocp.args.Composite(params=ocp.args.StandardRestore(target))
        )
    params = merge_params(restored["params"], frozen)
    with open(os.path.join(workdir, CLIP_CONFIG)) as f:
        clip_config = clip_lib.ClipConfig.from_hf(json.load(f))
    # The run's compute dtype; the towers unrolled (a run trained with scan_layers saved its
    # layers stacked: unstacked here, so every reader sees the ordinary per-layer params).
    options = model.clip_options(config)
    if options["scan_layers"]:
        stacked = clip_config.replace(scan_layers=True)
        params = {**params, "clip": clip_lib.unstack_layers(params["clip"], stacked)}
    clip_config = clip_config.replace(dtype=options["dtype"])
    return Restored(config, clip_config, jax.tree.map(np.asarray, params), int(step))


def load_params(workdir: str, step: int | None = None):
    """(config, clip_config, params) of a trained run: `restore` without the step."""
    config, clip_config, params, _ = restore(workdir, step)
    return config, clip_config, params


# =============================================================================
# Starting and resuming a run
# =============================================================================


def check_workdir(workdir) -> None:
    """RunError unless `workdir` is a writable folder, or could be made in one.

    Nothing is created: the folder is made once the inputs are known to be good. The test
    writes and removes a file (the permission bits alone would pass root on a read-only
    mount).
    """
    path = Path(workdir).absolute()
    probe = path
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        where = "is" if probe == path else f"is inside {probe}, which is"
        raise RunError(f"workdir {path} {where} a file, not a folder")
    try:
        fd, name = tempfile.mkstemp(dir=probe, prefix=".slapjax-write-test-")
        os.close(fd)
        os.unlink(name)
    except OSError as e:
        where = "" if probe == path else f" (it would be made in {probe})"
        raise RunError(f"workdir {path}{where} is not writable: {e.strerror}") from None


# Fields a run may resume with changed, and why none of them changes what is trained.
RESUMABLE = {
    "train.log_every": "when metrics are written and the loss is checked",
    "train.checkpoint_every": "when steps are saved: saving reads the state, never changes it",
    "train.keep_checkpoints": "how many saved steps are kept",
    "train.eval_every": "evaluation reads a copy of the parameters through its own loader",
    "train.eval_batches": "how much of the held-out set an evaluation reads",
    "data.egoexo_root": "only named in messages",
    "mesh.data": "the mesh only places the state: a step restores onto any mesh shape",
    "mesh.fsdp": "the mesh only places the state: a step restores onto any mesh shape",
    "mesh.min_shard_bytes": "which arrays are split over 'fsdp': placement, not numbers",
    "data.cache_budget_gb": "placement only; the cache's saved state refuses another layout",
}
# Why some tempting changes are refused.
NOT_RESUMABLE = {
    "data.worker_count": "the saved loader state is per worker and each worker batches its "
    "own records, so the batches depend on the count",
    "data.cache": "each loader draws its batches in its own order",
    "model.modes": "the head's out layer has K*5 outputs: the parameters differ",
    "train.epochs": "the learning rate of every step depends on the total step count unless "
    "optim.schedule is 'constant' with optim.warmup_fraction 0",
}


def _constant_rate(config: dict) -> bool:
    optim = config.get("optim", {})
    return optim.get("schedule") == "constant" and optim.get("warmup_fraction") == 0


def _flat(tree: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


_ABSENT = object()

# Fields added after run folders were first written, with the value the code assumes when a
# config.json lacks them: a resume that sets them to exactly that value changes nothing.
IMPLIED = {
    "model.scan_layers": False,
    "model.remat": "none",
    "train.accum_steps": 1,
    "mesh.data": -1,
    "mesh.fsdp": 1,
    "mesh.min_shard_bytes": 2**20,
    "data.cache": "none",
    "data.cache_budget_gb": 8.0,
    "model.modes": 1,
    "model.heading": False,
    "model.heading_weight": 0.1,  # read only with model.heading (which they lacked)
    **{f"augment.{k}": v for k, v in augment.DEFAULTS.items()},
}
# Fields that older configs hold but nothing reads any more (the dataset fixes them).
REMOVED = {"data.velocity_threshold", "data.seen_fraction", "data.heldout_fraction",
           "data.split_seed"}  # fmt: skip


def _same(field: str, old, new, new_config) -> bool:
    if old == new and type(old) is type(new):
        return True
    if old is _ABSENT and field in IMPLIED and new == IMPLIED[field]:
        return True
    if new is _ABSENT and field in REMOVED:
        return True
    # "auto" computes in what it resolves to on this backend (float32 on a CPU).
    return field == "model.dtype" and old == model.compute_dtype(new_config)


def _show(value) -> str:
    return "(absent)" if value is _ABSENT else json.dumps(value)


def config_changes(config: ml_collections.ConfigDict, workdir) -> dict[str, dict]:
    """How `config` differs from the one `workdir` was trained with, if it may resume with it.

    {} for a new run folder or the same config; {field: {"old", "new"}} when every
    difference is listed in RESUMABLE (or is train.epochs under a constant learning rate);
    otherwise RunError naming every field that differs, old -> new.
    """
    if not (Path(workdir).absolute() / CONFIG).exists():
        return {}
    old = config_dict(workdir)
    new = json.loads(json.dumps(config.to_dict()))  # tuples -> lists, as config.json holds
    flat_old, flat_new = _flat(old), _flat(new)
    changes, refused = {}, []
    for field in sorted(set(flat_old) | set(flat_new)):
        a, b = flat_old.get(field, _ABSENT), flat_new.get(field, _ABSENT)
        if _same(field, a, b, config):
            continue
        safe = field in RESUMABLE or (
            field == "train.epochs" and _constant_rate(old) and _constant_rate(new)
        )
        if safe:
            changes[field] = {"old": a, "new": b}
        else:
            why = f" ({NOT_RESUMABLE[field]})" if field in NOT_RESUMABLE else ""
            refused.append(f"{field} {_show(a)} -> {_show(b)}{why}")
    if refused:
        raise RunError(
            f"{Path(workdir).absolute()} was trained with another config; refusing to resume "
            f"with {', '.join(refused)}. Only {', '.join(RESUMABLE)} (and train.epochs under a "
            "constant learning rate) may change on resume; otherwise give a new --workdir"
        )
    return changes


def merge_params(trained, frozen):
    """One parameter tree from the trainable and the frozen leaves."""
    flat = {
        **traverse_util.flatten_dict(frozen, sep="/"),
        **traverse_util.flatten_dict(trained, sep="/"),
    }
    return traverse_util.unflatten_dict(flat, sep="/")


# =============================================================================
# The trainer's checkpointer
# =============================================================================


def manager(workdir, keep: int | None = None) -> ocp.CheckpointManager:
    """The orbax manager of `workdir`/checkpoints, keeping the newest `keep` steps (None: all)."""
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
    return ocp.CheckpointManager(
        os.path.join(os.path.abspath(workdir), CHECKPOINTS), options=options
    )


def _abstract(tree):
    """ShapeDtypeStructs with each array's sharding: an orbax restore target."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), tree)


# The input iterator's state as the step's data/ item holds it: grain's is bytes, the
# caches' a dict.
def _encode_iter_state(state) -> dict:
    if isinstance(state, bytes):
        return {"bytes": state.decode()}
    return {"json": state}


def _decode_iter_state(blob: dict):
    return blob["bytes"].encode() if "bytes" in blob else blob["json"]


class Checkpointer:
    """A training run's folder and checkpoints: verify, then make, restore, save and seal.

    Made before any work, it writes nothing: it refuses (RunError) a workdir that is not a
    writable folder or a config the run was not trained with, and picks the newest intact
    step to resume from (`start`, None for a new run), naming damaged newer ones
    (`damaged`, moved aside by `begin`). `begin` makes the folder once the inputs are good.
    Each saved step is sealed with its manifest once orbax has finished writing it, at the
    next `save` or at `seal`/`close`: between saves nothing writes. Used as a context, it
    seals what was saved and closes the manager on the way out, also after a failure (the
    steps saved before it are as good as any).
    """

    def __init__(self, workdir, config: ml_collections.ConfigDict, say=_say):
        self.workdir, self.config, self.say = Path(workdir).absolute(), config, say
        check_workdir(self.workdir)
        # One writer per run folder (process 0 for the job): taken before the folder is read,
        # so that what is resumed from is what nobody else is changing. A new folder is
        # locked by `begin`, which makes it.
        self._lock = lock_lib.RunLock(self.workdir, "slapjax train", say=say)
        # orbax logs a failed background save from every thread it ran in, with tracebacks;
        # the failure is reported once, as one StorageError line (see `_storage`).
        files.quiet_storage_logs()
        quiet_closed_loop()
        self._mngr: ocp.CheckpointManager | None = None
        self._unsealed: list[int] = []  # saved steps whose files have no manifest yet
        self._existed = self.workdir.is_dir()
        if self._existed:
            self._take_lock()
        try:
            self.changes = config_changes(config, self.workdir)
            self.start: int | None = None
            self.damaged: list[int] = []
            if checkpoint_steps(self.workdir):
                self.start, self.damaged, verified = pick_step(
                    self.workdir, say=say, items=TRAINER_ITEMS
                )
                if not verified:
                    say(unverified([step_dir(self.workdir, self.start)]))
                check_frozen(self.workdir)  # only export reads it, but damaged is damaged
        except BaseException:
            self._lock.release()
            raise

    def _take_lock(self) -> None:
        if jax.process_index() != 0:
            return
        try:
            self._lock.acquire()
        except lock_lib.LockError as e:
            raise RunError(str(e)) from None

    def begin(self, clip_config: clip_lib.ClipConfig, frozen) -> None:
        """Makes the run folder: damaged steps set aside (they would stop those steps from
        being saved again), config.json and clip_config.json written once (a resumed run
        keeps them; its allowed changes go to config_history.jsonl), frozen/ saved once."""
        os.makedirs(self.workdir, exist_ok=True)
        if not self._existed:
            self._take_lock()
            # Made by another writer since the checks (which it then locked): what was
            # checked is not what is here.
            if jax.process_index() == 0 and (
                (self.workdir / CONFIG).exists() or checkpoint_steps(self.workdir)
            ):
                self._lock.release()
                raise RunError(
                    f"{self.workdir}: another run started in this folder meanwhile; run again "
                    "to resume it, or use another --workdir"
                )
        if jax.process_index() == 0:
            for step in self.damaged:
                self.say(f"moved damaged step {step} to {set_aside(self.workdir, step)}")
            for name, value in (
                (CONFIG, self.config.to_dict()),
                (CLIP_CONFIG, clip_config.to_hf()),
            ):
                if not (self.workdir / name).exists():
                    with files.writing(self.workdir / name, "writing the run's config"):
                        files.atomic_write_json(self.workdir / name, value)
            if self.changes:
                when = time.strftime("%Y-%m-%dT%H:%M:%S%z")
                entry = {"time": when, "step": int(self.start or 0), "changes": self.changes}
                with files.writing(self.workdir / CONFIG_HISTORY, "recording the changes"):
                    record_config_change(self.workdir, entry)
                shown = ", ".join(f"{k} {v['old']} -> {v['new']}" for k, v in self.changes.items())
                self.say(f"resuming with {shown} (recorded in {CONFIG_HISTORY})")
        self._mngr = manager(self.workdir, self.config.train.keep_checkpoints)
        save_frozen(str(self.workdir), jax.tree.map(np.asarray, frozen))

    def restore(self, state) -> tuple[Any, Any]:
        """(`state` at step `start`, the input iterator's saved state).

        The parameters and optimizer state are read straight into `state`'s shardings,
        whatever mesh the step was saved on. A step that cannot be read (a file orbax fails
        on, which its manifest did not catch) is named, set aside and the next older intact
        step read instead, as `pick_step` does for a corrupt one; RunError when none is left
        or the saved trees do not match this run's.
        """
        problems: list[str] = []
        while True:
            try:
                return self._restore(state)
            except CheckpointCorrupt as e:
                bad = self.start
                problems.append(f"step {bad}: {e}")
                if jax.process_index() == 0:
                    target = set_aside(self.workdir, bad)
                    problems[-1] += f" (moved to {target})"
                    # The manager lists its steps when made: make it again without this one.
                    self._mngr.close()
                    self._mngr = manager(self.workdir, self.config.train.keep_checkpoints)
                picked = pick_step(
                    self.workdir, say=self.say, items=TRAINER_ITEMS, below=bad, problems=problems
                )
                self.start = picked.step
                if not picked.verified:
                    self.say(unverified([step_dir(self.workdir, self.start)]))

    def _restore(self, state) -> tuple[Any, Any]:
        folder = step_dir(self.workdir, self.start)
        try:
            with reading(folder, (ValueError,)):
                restored = self._mngr.restore(
                    self.start,
                    args=ocp.args.Composite(
                        params=ocp.args.StandardRestore(_abstract(state.params)),
                        opt_state=ocp.args.StandardRestore(_abstract(state.opt_state)),
                        data=ocp.args.JsonRestore(),
                    ),
                )
        except ValueError as e:
            raise RunError(
                f"{folder}: cannot resume, the checkpoint's parameters or optimizer state do not "
                f"match this run's ({str(e).splitlines()[0]}). It was written with another "
                "config or an older slapjax (the optimizer state became "
                "slapjax.optim.AdamWState); use a new --workdir, or start from its weights "
                "with an experiment that reads a parent run's parameters (e.g. finetune_head's "
                "from=)."
            ) from e
        state = state.replace(
            step=np.asarray(self.start, np.int32),
            params=restored["params"],
            opt_state=restored["opt_state"],
        )
        return state, _decode_iter_state(restored["data"])

    def save(self, step: int, state, data_state) -> None:
        """Saves `state`'s parameters and optimizer state and the iterator's `data_state` as
        `step` (orbax writes in the background); seals the previous save first."""
        self.seal()  # orbax's save waits for the previous one anyway
        self._unsealed.append(step)
        with self._storage(step):
            self._mngr.save(
                step,
                args=ocp.args.Composite(
                    params=ocp.args.StandardSave(state.params),
                    opt_state=ocp.args.StandardSave(state.opt_state),
                    data=ocp.args.JsonSave(_encode_iter_state(data_state)),
                ),
            )

    def seal(self) -> None:
        """Waits for orbax, then writes the manifest of every step saved since the last seal."""
        if not self._unsealed:
            return
        with self._storage(self._unsealed[-1]):
            # Only between saves: orbax has finished (and deleted what it drops), nothing
            # writes.
            self._mngr.wait_until_finished()
            for step in self._unsealed:
                if jax.process_index() == 0 and step_dir(self.workdir, step).is_dir():
                    with files.writing(step_dir(self.workdir, step), f"sealing step {step}"):
                        write_manifest(step_dir(self.workdir, step))
        self._unsealed.clear()

    @contextlib.contextmanager
    def _storage(self, step: int):
        """A storage failure while saving `step` becomes one StorageError naming the step;
        the unsealed steps' files are removed (orbax's temporary folders, and a finished
        step without its manifest), so that the next run resumes from the last sealed one."""
        try:
            with files.writing(step_dir(self.workdir, step), f"saving checkpoint step {step}"):
                yield
        except files.StorageError as e:
            for unsealed in self._unsealed:
                _remove_partial(self.workdir / CHECKPOINTS, str(unsealed))
                folder = step_dir(self.workdir, unsealed)
                if jax.process_index() == 0 and not (folder / MANIFEST).exists():
                    shutil.rmtree(folder, ignore_errors=True)
            self._unsealed.clear()
            done = [s for s in checkpoint_steps(self.workdir) if s < step]
            after = f"; the run resumes from step {done[-1]}" if done else ""
            raise files.StorageError(f"{e}{after}") from e

    def close(self, failing: bool = False) -> None:
        """Seals what was saved, closes the manager and releases the folder's lock.

        `failing`: an error is on its way out, and is the one to report: a failure here
        (e.g. orbax re-raising a failed background save) is dropped.
        """
        try:
            if self._mngr is not None:
                with contextlib.suppress(Exception):  # the error being raised is the one
                    self.seal()
                if failing:
                    with contextlib.suppress(Exception):
                        self._mngr.close()
                else:
                    self._mngr.close()
        finally:
            self._lock.release()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, kind, value, tb) -> None:
        self.close(failing=kind is not None)
