"""navigation.json (setup, summary, a row per episode) and navigation.md (a table, the figures)."""

from __future__ import annotations

import json
import os

from slapjax import files
from slapjax.navigation.episodes import SUCCESS_RADIUS


def write_report(
    out: str, summary: dict, rows: list[dict], setup: dict, figures: list[str]
) -> None:
    files.atomic_write_text(
        os.path.join(out, "navigation.json"),
        json.dumps({"setup": setup, "summary": summary, "episodes": rows}, indent=1),
    )

    def f(v, fmt="{:.3f}"):
        return "n/a" if v is None else fmt.format(v)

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
    lines += [f"![{os.path.basename(p)}]({os.path.basename(p)})" for p in figures]
    files.atomic_write_text(os.path.join(out, "navigation.md"), "\n".join(lines) + "\n")
