"""navigation.json (setup, summary, a row per episode) and navigation.md (a table, the figures).

With a mode comparison (`modes.compare`) navigation.json also holds `modes` and, with a
second run, `mixture` (its summary and episodes), and navigation.md a table of both.
"""

from __future__ import annotations

import json
import os

from slapjax import files
from slapjax.navigation.episodes import SUCCESS_RADIUS


def _f(v, fmt="{:.3f}"):
    return "n/a" if v is None else fmt.format(v)


def _modes_lines(modes: dict) -> list[str]:
    runs = modes["runs"]
    names = [k for k in ("unimodal", "mixture") if k in runs]
    head = " | ".join(f"{k} (K = {runs[k]['modes']}) success, SPL" for k in names)
    lines = [
        "## Multi-station tasks",
        "",
        f"Goal: the nearest (path length) reachable predicted mode of weight ≥ "
        f"{modes['min_weight']}. A multi-station task (its take did it at two or more "
        f"stations) succeeds at any of them (within {SUCCESS_RADIUS} m of where the person "
        "stood). Both runs navigate the same episodes.",
        "",
        f"| tasks | episodes | {head} | both / unimodal only / mixture only / neither | "
        "McNemar p |",
        "|---|---|" + "---|" * len(names) + "---|---|",
    ]
    for kind, label in (("multi_station", "multi-station"), ("single_station", "single-station")):
        cell = modes[kind]
        values = " | ".join(f"{_f(cell[k]['success'])}, {_f(cell[k]['spl'])}" for k in names)
        p = cell.get("paired")
        pair = (
            "n/a"
            if p is None
            else (f"{p['both']} / {p['unimodal_only']} / {p['mixture_only']} / {p['neither']}")
        )
        mcnemar = "n/a" if p is None else f"{p['mcnemar_p']:.3g}"
        lines.append(f"| {label} | {cell['unimodal']['n']} | {values} | {pair} | {mcnemar} |")
    return lines + [""]


def write_report(
    out: str,
    summary: dict,
    rows: list[dict],
    setup: dict,
    figures: list[str],
    modes: dict | None = None,
    mixture: dict | None = None,
) -> None:
    report = {"setup": setup, "summary": summary}
    if modes is not None:
        report["modes"] = modes
    if mixture is not None:
        report["mixture"] = mixture
    report["episodes"] = rows
    files.atomic_write_text(os.path.join(out, "navigation.json"), json.dumps(report, indent=1))
    f = _f

    s = summary
    lines = [
        "# Task-directed navigation",
        "",
        f"Command: `{setup['command']}`",
        "",
        f"Run: `{setup['workdir']}` (step {setup['step']}); {s['episodes']} episodes in "
        f"{len(setup['kitchens'])} held-in kitchens, unseen tasks only, starts: {setup['start']}, "
        f"seed {setup['seed']}; "
        f"robot radius {setup['robot_radius']} m, camera {setup['camera_pitch']} rad down at head "
        f"height, {setup['image_size']} px views.",
        "",
        f"Success: the path ends within max(σ_true, {SUCCESS_RADIUS} m) of the true region's mean "
        "(ground plane). SPL: success weighted by shortest / max(path, shortest), with the "
        "shortest path to that disc on the same grid.",
        "",
        "| metric | value |",
        "|---|---|",
        f"| success rate | {f(s['success_rate'])} |",
        f"| SPL | {f(s['spl'])} |",
        f"| success within 0.5 m | {f(s['success_rate_0.5m'])} |",
        f"| goal inside the predicted 2σ region | {f(s['goal_in_region_rate'])} |",
        f"| path / shortest (successes), mean | {f(s['path_ratio_mean'])} |",
        f"| path / shortest (successes), median | {f(s['path_ratio_median'])} |",
        f"| final distance to true mean, median (m) | {f(s['final_distance_median'])} |",
        f"| predicted mean error, median (m) | {f(s['pred_error_median'])} |",
        f"| collisions | {s['collisions']} |",
        f"| smallest clearance along any path (m) | {f(s['min_clearance'])} |",
        "",
    ]
    if modes is not None:
        lines += _modes_lines(modes)
    lines += [f"![{os.path.basename(p)}]({os.path.basename(p)})" for p in figures]
    files.atomic_write_text(os.path.join(out, "navigation.md"), "\n".join(lines) + "\n")
