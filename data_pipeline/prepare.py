# Over 500 lines: the selection, the --jobs pool (workers that exit with it) and the flags.
"""Ego-Exo4D takes (or the synthetic kitchens) -> prepared scenes.

    python -m data_pipeline prepare --root EGOEXO_ROOT --out DATA_DIR \\
        [--scenario-filter cooking] [--takes NAME ...] [--rephrasings FILE] \\
        [--image-size 224] [--frame-stride N | --sample-fps F] \\
        [--min-still-frames 10] [--velocity-threshold 0.1] [--video auto|full|448] \\
        [--mode-radius 0.5] [--max-modes 3] [--images still|all] [--jobs N] [--shard i/n]

    summary = prepare(root, out, PrepareOptions(image_size=224), takes=None)

It reads takes.json and the keystep train/val files, matches each annotation
to its take (by take_uid, then by name), selects the takes and prepares each
one (`data_pipeline.take_to_scene`: its images, the still frames or with
`--images all` every frame with a pose, moving or not; one region per task and
its modes, the places it is done in: visits of one segment each, merged within
`--mode-radius` m, at most `--max-modes`; each with its heading, which way the
person faced there) into
`DATA_DIR/scenes/<take_name>/` = `scene.json` (schema: `data_pipeline.scene`)
+ `frames/<index:06d>.jpg`.

Selection. Without `takes`, every take of takes.json with a keystep
annotation whose scenario matches the filter (its parent task, task or
annotation scenario contains it, in any case), not `is_dropped` and
downloaded; the others are counted as skipped, by reason. With `takes`, the
named takes that match the filter, dropped or not; a named take that is
unknown or has no annotation is a problem.

Scale. `--jobs N` prepares N takes at once, each in its own process (forked
from a fresh server process, never from the caller); every take is
independent, and the scenes, the lines printed (in take order: a take's
warnings, then its error), the summary and the exit status are those of the
serial run.
`--shard i/n` (1-based, as `slapjax sweep --shard`) keeps only the candidate
takes i, i + n, i + 2n, ... in the order the serial run goes through them
(takes.json's, or `takes`'), before selecting, so that n machines sharing one
download (a SLURM array: `--shard $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT`
with `--array=1-n`) between them prepare, skip and report every take exactly
once; the keystep files are read, and their problems reported, by each. `build
--data DIR1 DIR2 ...` takes the union of the shards' scenes.

Bad input (a missing or unreadable file, a corrupt video, NaN or missing
poses, a timesync cell that is not a number, a takes.json or keystep field of
the wrong type, an annotation naming an unknown take) gives one `error:` line
per problem naming the take and the file (and the row or field); the other
takes are still prepared; a summary ends the run. Frames whose timesync cell
is empty or NaN, or with no trajectory sample near their time, have no pose:
a `warning:` line names the file that lacks it. The exit status is 1 if any
take failed or any problem was found (2 for bad arguments or an unreadable
takes.json). A scene is written to a temporary folder and renamed into place,
so a failed take never leaves a partial scene (nor an empty output folder); a
scene from an earlier run is replaced only on success, and the temporary folders
a killed run left for the takes being prepared are removed first. `--jobs`
workers exit by themselves when the `prepare` that started them is gone (kill -9
included), and so, with them, the fork server and multiprocessing's resource tracker.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import multiprocessing
import multiprocessing.forkserver
import os
import shutil
import sys
import threading
import time
from pathlib import Path

from tqdm import tqdm

from data_pipeline import egoexo
from data_pipeline import egoexo_layout as layout
from data_pipeline.scene import SCENES_DIR, missing_folders
from data_pipeline.take_to_scene import IMAGES, VIDEOS, PrepareOptions, prepare_take
from slapjax import cli


@dataclasses.dataclass
class PrepareSummary:
    """What one `prepare` run did; `lines()` is the summary the command prints."""

    out: Path
    selected: list[str]  # take names, in takes.json (or `takes`) order
    prepared: list[str]
    failed: list[str]
    skipped: dict[str, int]  # reason -> number of takes
    problems: list[str]  # every `error:` line, without the prefix
    shard: tuple[int, int] = (1, 1)  # (i, n) of `--shard`

    @property
    def exit_status(self) -> int:
        return 1 if (self.problems or not self.prepared) else 0

    def lines(self) -> list[str]:
        i, n = self.shard
        out = [
            f"prepared {len(self.prepared)} of {len(self.selected)} selected takes "
            + (f"(shard {i}/{n}) " if n > 1 else "")
            + f"into {self.out / SCENES_DIR}"
        ]
        if self.skipped:
            out.append(
                "skipped: " + ", ".join(f"{n} ({why})" for why, n in sorted(self.skipped.items()))
            )
        if self.failed:
            out.append(f"failed: {len(self.failed)}: {', '.join(self.failed)}")
        other = len(self.problems) - len(self.failed)
        if other > 0:
            out.append(f"other problems: {other} (see the error lines above)")
        return out


def _read_rephrasings(path: Path) -> dict[str, list[str]]:
    try:
        table = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise egoexo.EgoExoError(path, f"unreadable JSON ({e})") from e
    if not isinstance(table, dict) or not all(
        isinstance(v, list) and all(isinstance(s, str) for s in v) for v in table.values()
    ):
        raise egoexo.EgoExoError(path, "expected a JSON object: description -> list of strings")
    return table


def _scenario_matches(take: egoexo.Take, record, pattern: str | None) -> bool:
    if not pattern:
        return True
    names = [take.parent_task_name, take.task_name, record.scenario if record else ""]
    return any(pattern.lower() in n.lower() for n in names if n)


def prepare(root, out, options: PrepareOptions, takes=None) -> PrepareSummary:
    """Prepares the selected takes of the Ego-Exo4D download `root` into `out/scenes/`.

    `takes`: take names to prepare (None: the selection in the module
    docstring). Problems with single takes are printed to stderr as `error:`
    lines and collected in the summary; the run goes on. Raises ValueError for
    bad options or when no keystep annotation file exists, and
    `egoexo.EgoExoError` for an unreadable takes.json or rephrasings file.
    """
    options.check()
    # Started now, the workers' server imports this module while the takes are selected.
    context = _worker_context() if options.jobs > 1 else None
    root, out = Path(root), Path(out)
    problems: list[str] = []

    def error(line: str) -> None:
        problems.append(line)
        tqdm.write(f"error: {line}", file=sys.stderr)

    def warn(line: str) -> None:
        tqdm.write(f"warning: {line}", file=sys.stderr)

    records = egoexo.read_takes_json(root)
    table = _read_rephrasings(Path(options.rephrasings)) if options.rephrasings else None

    # Keystep annotations, matched to takes.json by take_uid (then by name).
    by_uid = {str(r["take_uid"]): r for r in records}
    by_name = {r["take_name"]: r for r in records}
    keysteps: dict[str, egoexo.KeystepRecord] = {}
    found_any = False
    for rel in layout.KEYSTEP_FILES.values():
        path = root / rel
        if not path.exists():
            warn(f"{path}: not found")
            continue
        found_any = True
        try:
            file_records = egoexo.read_keysteps(path)
        except egoexo.EgoExoError as e:
            error(f"(all takes in it): {e}")
            continue
        for uid, rec in file_records.items():
            if uid not in by_uid:
                if rec.take_name in by_name:
                    uid = str(by_name[rec.take_name]["take_uid"])
                else:
                    error(
                        f"{rec.take_name or '?'} (take_uid {uid}): {path}: "
                        "the annotation names a take that is not in takes.json"
                    )
                    continue
            if uid in keysteps:
                keysteps[uid].segments.extend(rec.segments)
            else:
                keysteps[uid] = rec
    if not found_any:
        raise ValueError(f"no keystep annotations under {root / 'annotations'}")

    # Selection.
    explicit = takes is not None
    failed: list[str] = []
    skipped: dict[str, int] = {}
    selected = []
    shard_index, shard_count = options.shard
    candidates = takes or [r["take_name"] for r in records]
    for name in candidates[shard_index - 1 :: shard_count]:
        if name not in by_name:
            error(f"{name}: {root / layout.TAKES_JSON}: no such take")
            failed.append(name)
            continue
        try:
            take = egoexo.parse_take(root, by_name[name])
        except egoexo.EgoExoError as e:
            error(f"{name}: {e}")
            failed.append(name)
            continue
        record = keysteps.get(take.take_uid)
        reason = None
        if not _scenario_matches(take, record, options.scenario_filter):
            reason = "scenario filter"
        elif record is None:
            if explicit:
                error(f"{name}: {root / 'annotations'}: no keystep annotation for this take")
                failed.append(name)
                continue
            reason = "no keystep annotation"
        elif not explicit and take.is_dropped:
            reason = "is_dropped"
        elif not explicit and not take.take_dir.exists():
            reason = "not downloaded"
        if reason:
            skipped[reason] = skipped.get(reason, 0) + 1
            continue
        selected.append((take, record))

    remove_stale_temporaries(out / SCENES_DIR, [take.take_name for take, _ in selected])
    prepared = []
    jobs = [(root, take, record, out, options, table) for take, record in selected]
    for k, (warnings, problem) in enumerate(_run(jobs, options.jobs, context)):
        take = jobs[k][1]
        for line in warnings:
            warn(line)
        if problem is None:
            prepared.append(take.take_name)
        else:
            error(problem)
            failed.append(take.take_name)
    return PrepareSummary(
        out,
        [t.take_name for t, _ in selected],
        prepared,
        failed,
        skipped,
        problems,
        options.shard,
    )


def remove_stale_temporaries(scenes_dir: Path, takes) -> list[Path]:
    """Removes the `.<take>.<random>.tmp` folders of `takes` in `scenes_dir`; returns them.

    A take is written into such a folder and renamed into place; a run killed meanwhile
    leaves it behind. The take is about to be prepared again, by this run alone (each take
    belongs to one shard), so whatever such a folder holds is a dead run's.
    """
    if not scenes_dir.is_dir():
        return []
    takes, removed = set(takes), []
    for path in sorted(scenes_dir.iterdir()):
        name = path.name
        if path.is_dir() and name.startswith(".") and name.endswith(".tmp"):
            if name[1:-4].rsplit(".", 1)[0] in takes:
                shutil.rmtree(path, ignore_errors=True)
                removed.append(path)
    return removed


def _prepare_one(root, take, record, out, options, table) -> tuple[list[str], str | None]:
    """Prepares one take: (its warning lines, its error line or None), without the prefixes.

    Runs in a worker process under `--jobs`, so it prints nothing: the caller prints the
    lines in take order. There it does nothing once the run is stopped (`_stop`).
    """
    if _stop is not None and _stop.is_set():
        return [], None  # nobody reads it
    warnings = []
    try:
        prepare_take(
            root,
            take,
            record,
            out,
            options,
            table,
            warn=lambda line: warnings.append(f"{take.take_name}: {line}"),
        )
    except KeyboardInterrupt:  # Ctrl-C reaches every worker: none starts another take
        if _stop is not None:
            _stop.set()
        raise
    except egoexo.EgoExoError as e:
        return warnings, f"{take.take_name}: {e}"
    except Exception as e:  # one bad take must not stop the others
        return warnings, f"{take.take_name}: {take.take_dir}: {type(e).__name__}: {e}"
    return warnings, None


# In a `--jobs` worker: the run's stop event, set when it is interrupted.
_stop = None


def _running(pid: int) -> bool:
    """`pid` exists and is not a zombie (a killed parent waits as one for its own parent)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False
    except OSError:  # no /proc: ask the kernel whether it exists at all
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            pass
        return True


def exit_with(owner: int, poll_s: float = 0.2) -> threading.Thread:
    """Ends this process once `owner` (the `prepare` that started it) is gone, by any means.

    A worker's parent is the fork server, not `owner`, so PR_SET_PDEATHSIG would wait for
    the server; after a kill -9 of `prepare` nobody tells the pool to stop, and its workers
    would go on writing into --out. A daemon thread polls `owner` instead.
    """

    def watch():
        while _running(owner):
            time.sleep(poll_s)
        os._exit(1)

    thread = threading.Thread(target=watch, name="prepare-exit-with-owner", daemon=True)
    thread.start()
    return thread


def _init_worker(stop, owner: int) -> None:
    global _stop
    _stop = stop
    exit_with(owner)


def _worker_context():
    """How `--jobs` workers start: forked from a fresh server process, started here.

    The server imports this module once, so each worker starts in milliseconds; the caller,
    which may run threads (JAX's, a test's), is never forked.
    """
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload([__name__])
    multiprocessing.forkserver.ensure_running()
    return context


def _run(jobs: list[tuple], processes: int, context):
    """Yields `_prepare_one(*job)` for each job, in order, from up to `processes` processes."""
    # The progress bar only on a terminal (disable=None): piped stderr keeps just the lines.
    bar = tqdm(total=len(jobs), desc="prepare", unit="take", file=sys.stderr, disable=None)
    with bar:
        if processes == 1 or len(jobs) <= 1:
            for job in jobs:
                yield _prepare_one(*job)
                bar.update()
            return
        # The workers share out/scenes/: made here, so that a failing take (which removes the
        # folders it made, when empty) cannot remove it under another; removed at the end
        # if no take landed in it, as the serial run leaves it.
        scenes_dir = Path(jobs[0][3]) / SCENES_DIR
        created = missing_folders(scenes_dir)
        scenes_dir.mkdir(parents=True, exist_ok=True)
        stop = context.Event()
        pool = concurrent.futures.ProcessPoolExecutor(
            min(processes, len(jobs)),
            context,
            initializer=_init_worker,
            initargs=(stop, os.getpid()),
        )
        try:
            futures = [pool.submit(_prepare_one, *job) for job in jobs]
            done = 0  # the results up to here are yielded; the bar counts finished takes
            for _ in concurrent.futures.as_completed(futures):
                bar.update()
                while done < len(futures) and futures[done].done():
                    yield futures[done].result()
                    done += 1
        except BaseException:  # interrupted: the takes already queued to workers are skipped
            stop.set()
            raise
        finally:
            pool.shutdown(cancel_futures=True)
            for folder in created:  # deepest first
                try:
                    folder.rmdir()
                except OSError:  # not empty: a scene is in it
                    break


# ---------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    defaults = PrepareOptions()
    p = argparse.ArgumentParser(
        prog="python -m data_pipeline prepare",
        description="Ego-Exo4D takes -> prepared scenes (DATA_DIR/scenes/<take>/scene.json).",
    )
    p.add_argument("--root", required=True, type=Path, help="Ego-Exo4D download root")
    p.add_argument("--out", required=True, type=Path, help="DATA_DIR for the prepared scenes")
    p.add_argument(
        "--scenario-filter",
        default=defaults.scenario_filter,
        help="keep takes whose scenario matches (case-insensitive), e.g. cooking",
    )
    p.add_argument(
        "--takes", nargs="+", default=None, metavar="NAME", help="prepare only these takes"
    )
    p.add_argument(
        "--rephrasings",
        type=Path,
        default=defaults.rephrasings,
        help="JSON object: task description -> list of rephrasings",
    )
    p.add_argument("--image-size", type=int, default=defaults.image_size)
    rate = p.add_mutually_exclusive_group()
    rate.add_argument(
        "--frame-stride",
        type=int,
        default=defaults.frame_stride,
        help="keep every N-th video frame (of those --images keeps)",
    )
    rate.add_argument(
        "--sample-fps",
        type=float,
        default=defaults.sample_fps,
        help="keep about this many frames per second (default %(default)s)",
    )
    p.add_argument(
        "--min-still-frames",
        type=int,
        default=defaults.min_still_frames,
        help="drop tasks with fewer still frames (default %(default)s)",
    )
    p.add_argument(
        "--velocity-threshold",
        type=float,
        default=defaults.velocity_threshold,
        help="still below this device speed, m/s (default %(default)s)",
    )
    p.add_argument(
        "--video",
        choices=VIDEOS,
        default=defaults.video,
        help="which RGB video to decode; auto: the 448 px copy when present "
        "and --image-size <= 448",
    )
    p.add_argument(
        "--mode-radius",
        type=float,
        default=defaults.mode_radius,
        metavar="M",
        help="a task's visits (one per segment) whose centres lie within M metres on the "
        "ground plane are one mode of its region (default %(default)s)",
    )
    p.add_argument(
        "--max-modes",
        type=int,
        default=defaults.max_modes,
        metavar="K",
        help="at most K modes per task: past K the lightest is merged into the nearest "
        "(default %(default)s)",
    )
    p.add_argument(
        "--images",
        choices=IMAGES,
        default=defaults.images,
        help="which frames become images: the still ones (the paper's, default) or all with a "
        "pose, moving or not (each then records `still`); the regions are fitted to the still "
        "frames either way",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=defaults.jobs,
        help="prepare this many takes at once, one process each (default %(default)s)",
    )
    p.add_argument(
        "--shard",
        default="1/1",
        metavar="I/N",
        help="prepare only the takes I, I+N, I+2N, ... (1-based), e.g. one of N machines",
    )
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        options = PrepareOptions(
            image_size=args.image_size,
            frame_stride=args.frame_stride,
            sample_fps=args.sample_fps,
            min_still_frames=args.min_still_frames,
            velocity_threshold=args.velocity_threshold,
            video=args.video,
            scenario_filter=args.scenario_filter,
            rephrasings=args.rephrasings,
            mode_radius=args.mode_radius,
            max_modes=args.max_modes,
            images=args.images,
            jobs=args.jobs,
            shard=cli.parse_shard(args.shard),
        )
        summary = prepare(args.root, args.out, options, takes=args.takes)
    except (ValueError, egoexo.EgoExoError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for line in summary.lines():
        print(line)
    return summary.exit_status


if __name__ == "__main__":
    sys.exit(main())
