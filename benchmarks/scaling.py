"""Scaling correctness: the same steps on 1, 2, 4, 8 devices and on two processes agree.

    .venv/bin/python -m benchmarks.scaling [--devices 1 2 4 8] [--steps 3] [--no-distributed]

Each configuration runs in its own subprocess (the device count is fixed when JAX starts):
N fake CPU devices through XLA_FLAGS=--xla_force_host_platform_device_count=N, and a
two-process job on localhost through `jax.distributed` (JAX_COORDINATOR_ADDRESS,
JAX_NUM_PROCESSES, JAX_PROCESS_ID, read by `slapjax.train.maybe_initialize_distributed`),
where each process feeds only its half of the batch. Every run trains the synthetic recipe's
step (E_V trained, rephrasings sampled) for a few steps on the same batch from the same
weights; the losses must equal the 1-device run's within `--atol`. A check of the sharding,
not a speed claim: fake devices share the same cores.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys

from benchmarks import common

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BATCH = 16


def worker(steps: int, recipe: str = "synthetic") -> None:
    from slapjax import train

    train.maybe_initialize_distributed()
    import jax

    from benchmarks import train_step as ts

    setup = ts.make_setup(recipe)
    grouped, _ = ts.make_batches(setup, BATCH)
    step = ts.StepFn(setup)
    # Each process contributes its own rows of the global batch, as the trainer's loaders do.
    n, i = jax.process_count(), jax.process_index()
    local = {k: v[i * BATCH // n : (i + 1) * BATCH // n] for k, v in grouped.items()}
    batch = step.shard(local)
    losses = [float(step(batch)["loss"]) for _ in range(steps)]
    assert step.traces == 1, step.traces
    if i == 0:
        print(json.dumps({"devices": jax.device_count(), "processes": n, "losses": losses}))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _env(devices: int, **extra) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", **extra)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    return env


def _result(proc_out: str) -> dict:
    return json.loads(proc_out.strip().splitlines()[-1])


def _wait(procs, timeout: int, what: str) -> list[str]:
    outs = []
    for p in procs:
        try:
            out, err = p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
        if p.returncode:
            raise RuntimeError(f"{what} failed:\n{err[-3000:]}")
        outs.append(out)
    return outs


def run(
    devices=(1, 2, 4, 8),
    steps: int = 3,
    distributed: bool = True,
    jobs: int = 2,
    timeout: int = 600,
    recipe: str = "synthetic",
):
    """Rows {label, devices, processes, losses, max_abs_diff}; `jobs` subprocesses at a time."""
    cmd = [sys.executable, "-m", "benchmarks.scaling", "--worker", "--steps", str(steps)]
    cmd += ["--recipe", recipe]

    def spawn(n, **extra):
        return subprocess.Popen(
            cmd,
            env=_env(n, **extra),
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )

    rows = []
    devices = list(devices)
    for start in range(0, len(devices), jobs):
        group = devices[start : start + jobs]
        outs = _wait([spawn(n) for n in group], timeout, f"the run on {group} devices")
        for n, out in zip(group, outs, strict=True):
            rows.append({"label": f"{n} device(s), 1 process", **_result(out)})
    if distributed:
        address = f"localhost:{_free_port()}"
        procs = [
            spawn(1, JAX_COORDINATOR_ADDRESS=address, JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(i))
            for i in range(2)
        ]
        outs = _wait(procs, timeout, "the jax.distributed run")
        rows.append({"label": "2 processes x 1 device (jax.distributed)", **_result(outs[0])})
    base = rows[0]["losses"]
    for r in rows:
        r["max_abs_diff"] = max(abs(a - b) for a, b in zip(r["losses"], base, strict=True))
    return rows


def report(rows, atol: float) -> list[str]:
    lines = [f"{'run':<44}{'losses':<36}{'max |diff|':>12}"]
    for r in rows:
        losses = ", ".join(f"{x:.6f}" for x in r["losses"])
        ok = "ok" if r["max_abs_diff"] <= atol else "MISMATCH"
        lines.append(f"{r['label']:<44}{losses:<36}{r['max_abs_diff']:>12.1e} {ok}")
    return lines


def run_report(atol: float = 1e-5, **kwargs) -> dict:
    """`run`'s rows with the tolerance they are judged by: the form `benchmarks.run_all`
    reports."""
    rows = run(**kwargs)
    return {"rows": rows, "atol": atol, "ok": all(r["max_abs_diff"] <= atol for r in rows)}


def markdown(result: dict) -> str:
    return common.code_block(report(result["rows"], result["atol"]))


def figures(result: dict) -> dict:
    return {f"{r['label']}: max abs loss diff": r["max_abs_diff"] for r in result["rows"]}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4, 8])
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--atol", type=float, default=1e-5)
    parser.add_argument("--no-distributed", action="store_true")
    parser.add_argument("--jobs", type=int, default=2, help="subprocesses at a time")
    parser.add_argument("--recipe", default="synthetic", help="benchmarks.train_step's recipe")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        worker(args.steps, args.recipe)
        return None
    rows = run(args.devices, args.steps, not args.no_distributed, args.jobs, recipe=args.recipe)
    print("\n".join(report(rows, args.atol)))
    if any(r["max_abs_diff"] > args.atol for r in rows):
        sys.exit(1)
    return rows


if __name__ == "__main__":
    main()
