"""Navigation beside the tables: a link to what `make navigate` wrote, with its table.

`make navigate EXP=...` (`python -m slapjax navigate --table`) writes RUN/navigation/
navigation.json and .md: seen and unseen tasks x station and free starts, for one view and
for four (`slapjax.navigation.navigate_table`). Navigation renders its own views and runs
long, so the evaluation does not navigate; this section links the report and copies its
table when one is there (an older one-setting report: its success, SPL and error), and
otherwise says which command writes it.
"""

from __future__ import annotations

import json
import os

from slapjax.evaluators.records import Context

FOLDER = "navigation"
NAVIGATION_JSON = "navigation.json"


def compute(ctx: Context, report: dict) -> dict:
    path = os.path.join(ctx.workdir, FOLDER, NAVIGATION_JSON)
    if not os.path.exists(path):
        return {"navigation": None}
    with open(path) as f:
        nav = json.load(f)
    entry = {"report": f"{FOLDER}/navigation.md", "setup": nav.get("setup", {})}
    if "tables" in nav:
        entry["tables"] = nav["tables"]
    elif "summary" in nav:
        entry["summary"] = {
            k: nav["summary"].get(k) for k in ("episodes", "success_rate", "spl", "collisions")
        }
        entry["summary"]["pred_error"] = nav["summary"].get("pred_error_median")
    return {"navigation": entry}


def plot(ctx: Context, report: dict) -> dict:
    return {}


def markdown(r: dict) -> list[str]:
    nav = r.get("navigation")
    out = ["## Navigation (the paper's section V)", ""]
    if not nav:
        return [
            *out,
            "Not navigated yet: `make navigate EXP=<experiment>` (`python -m slapjax navigate "
            "--table`) writes navigation/navigation.md here, seen and unseen tasks from "
            "station and free starts, with one view and with four.",
            "",
        ]
    out += [f"The navigation report: [{nav['report']}]({nav['report']}).", ""]
    if "tables" in nav:
        from slapjax.navigation import report as nav_report

        lines = nav_report.table_lines(
            {"setup": nav["setup"], "tables": nav["tables"]}, link_prefix=f"{FOLDER}/"
        )
        # Its table, without its title and setup (the linked report has those).
        start = next(i for i, line in enumerate(lines) if line.startswith("| tasks"))
        return out + lines[start:]
    s = nav.get("summary") or {}
    if s:
        out += [
            f"One setting ({nav['setup'].get('tasks', 'unseen')} tasks, "
            f"{nav['setup'].get('start', 'station')} starts): {s['episodes']} episodes, "
            f"success {s['success_rate']:.0%}, SPL {s['spl']:.2f}, median error "
            f"{s['pred_error']:.2f} m, {s['collisions']} collisions.",
            "",
        ]
    return out
