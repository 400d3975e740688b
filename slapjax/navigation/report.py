"""navigation.json (setup, summary, a row per episode) and navigation.md (a table, the figures).

With a mode comparison (`modes.compare`) navigation.json also holds `modes` and, with a
second run, `mixture` (its summary and episodes), and navigation.md a table of both.

The table of several settings (`write_table`, `navigate --table`): seen and unseen tasks x
station and free starts, per number of views, each cell with its episodes, success, SPL and
prediction error and a link to its own one-setting report.
"""

from __future__ import annotations

import json
import os

import numpy as np

from slapjax import files
from slapjax.navigation import facing, modes
from slapjax.navigation.episodes import SUCCESS_RADIUS

TASK_WORDS = {
    "unseen": "unseen tasks only",
    "seen": "seen tasks done at one station",
    "multi_station": "tasks done at two or more stations",
    "all": "every task",
}


def _views(n: int) -> str:
    if n == 1:
        return "one view"
    return f"{n} views at equal headings fused before planning"


def _f(v, fmt="{:.3f}"):
    return "n/a" if v is None else fmt.format(v)


def _goal_text(modes: dict) -> str:
    """How a mixture's goal was chosen (`modes.GOAL_RULE`; reports written before the rule
    was recorded used "nearest")."""
    if modes.get("goal_rule", "nearest") == "heaviest":
        return "Goal: the heaviest predicted mode with a reachable cell."
    return (
        f"Goal: the nearest (path length) reachable predicted mode of weight ≥ "
        f"{modes['min_weight']}."
    )


def _modes_lines(modes: dict) -> list[str]:
    runs = modes["runs"]
    names = [k for k in ("unimodal", "mixture") if k in runs]
    head = " | ".join(f"{k} (K = {runs[k]['modes']}) success, SPL" for k in names)
    lines = [
        "## Multi-station tasks",
        "",
        _goal_text(modes) + " A multi-station task (its take did it at two or more "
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


def _heading_lines(s: dict) -> list[str]:
    """navigation.md's heading table: the predicted heading against the arrival direction."""
    tol = f"{np.degrees(facing.HEADING_TOLERANCE):.0f}°"
    return [
        "## Facing the task",
        "",
        f"The robot ends turned to its predicted heading of the goal. Success with heading: "
        f"position success and the heading within {tol} of the true one (the demonstrations' "
        "facing where the path ends). Without a heading a robot faces along its last step "
        "(arrival direction), shown for the same episodes. Errors: median over the position "
        "successes.",
        "",
        "| heading | success with heading | of position success | error, median (°) |",
        "|---|---|---|---|",
        f"| predicted | {_f(s['heading_success_rate'])} | "
        f"{_f(s['heading_success_ratio'], '{:.0%}')} | "
        f"{_f(s['heading_error_median_deg'], '{:.1f}')} |",
        f"| arrival direction | {_f(s['path_heading_success_rate'])} | "
        f"{_f(_ratio(s['path_heading_success_rate'], s['success_rate']), '{:.0%}')} | "
        f"{_f(s['path_heading_error_median_deg'], '{:.1f}')} |",
        "",
    ]


def _ratio(a, b):
    return a / b if a is not None and b else None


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
    tasks = TASK_WORDS[setup.get("tasks", "unseen")]
    lines = [
        "# Task-directed navigation",
        "",
        f"Command: `{setup['command']}`",
        "",
        f"Run: `{setup['workdir']}` (step {setup['step']}); {s['episodes']} episodes in "
        f"{len(setup['kitchens'])} held-in kitchens, tasks: {tasks}, "
        f"starts: {setup['start']}, {_views(setup.get('look_around', 1))}"
        + (
            f" (fusion {setup['fusion']})"
            if setup.get("fusion", "product") != "product" and setup.get("look_around", 1) > 1
            else ""
        )
        + f", seed {setup['seed']}; "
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
    if "heading_success_rate" in s:
        lines += _heading_lines(s)
    if modes is not None:
        lines += _modes_lines(modes)
    lines += [f"![{os.path.basename(p)}]({os.path.basename(p)})" for p in figures]
    files.atomic_write_text(os.path.join(out, "navigation.md"), "\n".join(lines) + "\n")


TABLE_JSON = "navigation.json"
TABLE_MD = "navigation.md"


def _cell(eps: list, summary: dict, sub: str | None, tasks: str, start: str, n: int) -> dict:
    out = {
        "tasks": tasks,
        "start": start,
        "look_around": n,
        "episodes": summary["episodes"],
        "success": summary["success_rate"],
        "spl": summary["spl"],
        "pred_error": summary["pred_error_median"],
        "pred_error_mean": summary["pred_error_mean"],
        "success_0.5m": summary["success_rate_0.5m"],
        "collisions": summary["collisions"],
        "min_clearance": summary["min_clearance"],
    }
    if "heading_success_rate" in summary:  # a run with a heading (`facing`)
        out["heading_success"] = summary["heading_success_rate"]
        out["heading_success_ratio"] = summary["heading_success_ratio"]
        out["path_heading_success"] = summary["path_heading_success_rate"]
        out["heading_error"] = summary["heading_error_median_deg"]
    if sub is not None:
        out["report"] = f"{sub}/{TABLE_MD}"
    return out


def paired(a: list, b: list) -> dict:
    """Success of the same episodes with one view (a) and with N (b): counts, McNemar's p."""
    return modes.paired(a, b, ("one_view", "n_views"))


def write_table(out: str | None, setup: dict, cells: dict) -> dict:
    """The table's navigation.json (and .md) in `out`; returns its dict.

    cells: {N views: {cell name: (episodes, summary, report subfolder or None)}}, the cells
    named `{tasks}_{start}`. navigation.json: {"setup", "tables": {"N": {cell name: {tasks,
    start, look_around, episodes, success, spl, pred_error (median, m), pred_error_mean,
    success_0.5m, collisions, min_clearance, report, and for N > 1 with a one-view table,
    paired_with_one_view (`paired`)}}}}.
    """
    tables = {}
    for n, row in cells.items():
        tables[str(n)] = {}
        for name, (eps, summary, sub) in row.items():
            tasks, start = name.rsplit("_", 1)
            cell = _cell(eps, summary, sub, tasks, start, n)
            if n != 1 and 1 in cells and name in cells[1]:
                cell["paired_with_one_view"] = paired(cells[1][name][0], eps)
            tables[str(n)][name] = cell
    report = {"setup": setup, "tables": tables}
    if out is None:
        return report
    os.makedirs(out, exist_ok=True)
    files.atomic_write_text(os.path.join(out, TABLE_JSON), json.dumps(report, indent=1))
    files.atomic_write_text(os.path.join(out, TABLE_MD), "\n".join(table_lines(report)) + "\n")
    return report


def table_lines(report: dict, link_prefix: str = "") -> list[str]:
    """navigation.md of the table (`write_table`); `link_prefix` goes before each cell's
    report link (another folder's report.md links them from there)."""
    setup, tables = report["setup"], report["tables"]
    ns = list(tables)
    heading = any("heading_success" in c for n in ns for c in tables[n].values())
    names = list(dict.fromkeys(name for n in ns for name in tables[n]))  # a partial table too
    head = "".join(f" success, SPL, error (N = {n}) |" for n in ns)
    paired_ns = [n for n in ns if n != "1" and "1" in tables]
    head += "".join(f" N = {n} vs 1: both / 1 only / {n} only / neither, p |" for n in paired_ns)
    lines = [
        "# Navigation: what a robot meets",
        "",
        f"Command: `{setup['command']}`",
        "",
        f"Run: `{setup['workdir']}` (step {setup['step']}); {setup['episodes']} episodes per "
        f"cell in {len(setup['kitchens'])} held-in kitchens, seed {setup['seed']} (every "
        f"cell's episodes are the same for every N); robot radius {setup['robot_radius']} m, "
        f"camera {setup['camera_pitch']} rad down at head height, {setup['image_size']} px "
        "views. Tasks: the held-in kitchens' seen tasks done at one station, or their unseen "
        "tasks. Starts: another station's standing spot facing it (station), or anywhere on "
        "the free floor with any heading (free). N: views at equal headings from the start, "
        "fused before planning (the product of the views' Gaussians; a mixture run merges "
        "their modes)"
        + (
            f" of the views the fusion rule {setup['fusion']} keeps (`slapjax.fusion`)."
            if setup.get("fusion", "product") != "product"
            else "."
        ),
        "",
        f"Success: the path ends within max(σ_true, {SUCCESS_RADIUS} m) of the true region's "
        "mean (for a task done at several stations, of any of them); SPL: success weighted "
        "by shortest / max(path, shortest); error: the median distance of the predicted "
        "mean from the truth (m)."
        + (
            " Facing: success with the robot's final heading (its predicted one) within "
            f"{np.degrees(facing.HEADING_TOLERANCE):.0f}° of the true heading."
            if heading
            else ""
        ),
        "",
        f"| tasks | start | episodes |{head} collisions |",
        "|---|---|---|" + "---|" * (len(ns) + len(paired_ns)) + "---|",
    ]
    for name in names:
        first = next(tables[n][name] for n in ns if name in tables[n])
        row = [first["tasks"], first["start"], str(first["episodes"])]
        for n in ns:
            c = tables[n].get(name)
            if c is None:
                row.append("not yet")
                continue
            text = f"{_f(c['success'], '{:.0%}')}, {_f(c['spl'], '{:.2f}')}, {_f(c['pred_error'])}"
            if "heading_success" in c:
                text += f" (facing {_f(c['heading_success'], '{:.0%}')})"
            if "report" in c:
                text = f"[{text}]({link_prefix}{c['report']})"
            row.append(text)
        for n in paired_ns:
            p = tables[n].get(name, {}).get("paired_with_one_view")
            row.append(
                "n/a"
                if p is None
                else f"{p['both']} / {p['one_view_only']} / {p['n_views_only']} / "
                f"{p['neither']}, {p['mcnemar_p']:.2g}"
            )
        row.append(" / ".join(str(tables[n][name]["collisions"]) for n in ns if name in tables[n]))
        lines.append("| " + " | ".join(row) + " |")
    if setup.get("complete") is False:
        lines += ["", "Partial: the cells navigated so far (the table is rewritten after each)."]
    return lines + [""]
