"""compare_reports: every number compared, timings and paths left out, differences named."""

import json

import numpy as np

from experiments.orchestrate import compare_reports as cr


def report(**changes):
    r = {
        "cells": {"unseen": {"mean": 0.9355, "n": 47}, "seen": {"mean": float("nan")}},
        "workdir": "/tmp/runs/synthetic",
        "plots": ["runs/synthetic/map.png"],
        "online": {"update_seconds": {"p50": 0.31}, "wall_s": 12.5, "t": 3.94},
        "rows": [{"loss": 1.25, "steps_per_s": 4.0, "epoch": 0.5}],
        "label": "SLAP",
    }
    for path, value in changes.items():
        *keys, last = path.split("__")
        node = r
        for k in keys:
            node = node[int(k)] if isinstance(node, list) else node[k]
        node[last] = value
    return r


def run(tmp_path, a, b, *args):
    for name, doc in (("a.json", a), ("b.json", b)):
        (tmp_path / name).write_text(json.dumps(doc))
    return cr.main([str(tmp_path / "a.json"), str(tmp_path / "b.json"), *args])


def test_timings_and_paths_aside_the_reports_agree(tmp_path, capsys):
    other = report(
        workdir="/elsewhere/synthetic",
        online__wall_s=99.0,
        online__update_seconds={"p50": 0.5},
        rows__0__steps_per_s=1.0,
    )
    assert run(tmp_path, report(), other) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("identical: 6 numbers compared")  # NaN equals NaN


def test_one_ulp_anywhere_is_a_named_difference(tmp_path, capsys):
    nudged = float(np.nextafter(1.25, 2.0))
    for change, where in (
        ({"rows__0__loss": nudged}, "rows[0].loss"),
        ({"online__t": 3.9400000000000004}, "online.t"),
        ({"cells__unseen__n": 46}, "cells.unseen.n"),
        ({"label": "SLAP (K = 3)"}, "label"),
    ):
        assert run(tmp_path, report(), report(**change)) == 1
        out = capsys.readouterr().out
        assert out.startswith(f"{where}: ") and "1 differences" in out
    assert run(tmp_path, report(), report(rows__0__loss=nudged), "--rtol", "1e-6") == 0


def test_missing_fields_rows_and_files(tmp_path, capsys):
    shorter = report()
    shorter["rows"] = []
    del shorter["cells"]["seen"]
    assert run(tmp_path, report(), shorter) == 1
    out = capsys.readouterr().out
    assert "cells.seen: only in the first" in out and "rows: 1 items != 0 items" in out
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / "a" / "metrics.jsonl").write_text('{"step": 5, "loss": 1.0}\n')
    (tmp_path / "b" / "metrics.jsonl").write_text('{"step": 5, "loss": 1.5}\n')
    assert cr.main([str(tmp_path / "a"), str(tmp_path / "b")]) == 1
    assert "metrics.jsonl[0].loss: 1.0 != 1.5" in capsys.readouterr().out


def test_an_unreadable_input_is_one_line_naming_it(tmp_path, capsys):
    (tmp_path / "bad.json").write_text("{not json")
    assert cr.main([str(tmp_path / "bad.json"), str(tmp_path / "bad.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {tmp_path / 'bad.json'}: not JSON") and "\n" not in err
