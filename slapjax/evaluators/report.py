"""`evaluate(workdir, ...)`: every section of the report, then report.json and report.md.

The run's own `config.json` says which data, kitchens and pretrained CLIP it
used. Test kitchens are the kitchens the run trained on (`data.kitchens`
minus `data.exclude_kitchens`, `data.takes`; `slapjax.selection`). The
methods (`methods`) predict every pair of the test records once; then each
section of SECTIONS computes its entry of the report, draws its figure and
writes its part of report.md.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from slapjax import files
from slapjax import model as model_lib
from slapjax.evaluators import finetune as fine_tuning  # `finetune` is evaluate's flag
from slapjax.evaluators import grounding, heading, localization, maps, online, rephrasing
from slapjax.evaluators import modes as multimode  # `modes` is evaluate's flag
from slapjax.evaluators import navigation as nav_section  # beside slapjax.navigation
from slapjax.evaluators.methods import ClipNN, Slap
from slapjax.evaluators.records import Context, Embeddings, EvalError, Records
from slapjax.selection import Selection

# In report order. Each has compute(ctx, report) -> {key: entry},
# plot(ctx, report) -> {plot name: file(s)} and markdown(report) -> lines.
SECTIONS = (
    grounding,
    localization,
    heading,
    rephrasing,
    fine_tuning,
    online,
    multimode,
    nav_section,
    maps,
)


def section_name(section) -> str:
    """A section's name for `evaluate(only=...)` and `eval --only`: its module's."""
    return section.__name__.rsplit(".", 1)[-1]


SECTION_NAMES = tuple(section_name(s) for s in SECTIONS)


def evaluate(
    workdir: str,
    *,
    frozen: str | None = None,
    finetune: str | None = None,
    clip: str | None = None,
    ground_truth: str | None = None,
    modes: str | None = None,
    data_dir: str | None = None,
    seed: int = 0,
    batch_size: int = 64,
    progress: bool = True,
    only=None,
) -> dict:
    """Evaluates the run in `workdir`; writes report.md, report.json and plots there.

    `only`: names of sections (`SECTION_NAMES`) to run, e.g. ("localization",), Table I with
    the novel-view cells; then the report is written as report_<names>.json / .md beside
    the full one, which is left as it was.

    `frozen`: the E_V-frozen run; `finetune`: a folder of fine-tuning runs;
    `clip`: the pretrained CLIP for CLIP-NN (default: the run's clip.init);
    `ground_truth`: synth_ground_truth.json for maps (default: found next to
    the synthetic data, if any); `modes`: a mixture run (model.modes > 1) the
    modes section compares with this one; `data_dir`: overrides the run's data.dir.
    Returns the report dict (what report.json holds).
    """
    t0 = time.time()
    sections = SECTIONS
    if only is not None:
        only = [only] if isinstance(only, str) else list(only)
        unknown = sorted(set(only) - set(SECTION_NAMES))
        if unknown or not only:
            raise ValueError(
                f"evaluate: unknown section(s) {unknown or only}; known: {', '.join(SECTION_NAMES)}"
            )
        sections = tuple(s for s in SECTIONS if section_name(s) in only)

    def say(msg):
        if progress:
            print(f"[eval {time.time() - t0:5.0f}s] {msg}", flush=True)

    workdir = os.path.abspath(workdir)
    slap = Slap.load(workdir)
    config = slap.run.config
    data_dir = data_dir or config.data.dir
    records = Records.load(data_dir)
    emb = Embeddings(records, batch_size=batch_size, progress=progress)
    selection = Selection.from_config(config)
    test_rows = records.selected(selection)
    if not test_rows.any():
        raise EvalError(f"{workdir}: no records of the kitchens the run trained on in {data_dir}")
    report = {
        "run": workdir,
        "data_dir": os.path.abspath(data_dir),
        "test_kitchens": sorted(set(records.meta["kitchen"][test_rows].tolist())),
        "excluded_kitchens": selection.exclude_kitchens,
        "seed": seed,
    }

    # --- the methods, each predicting every pair of the test records ----------
    say(f"SLAP ({workdir}) on {int(test_rows.sum())} images")
    methods = {"slap": slap}
    preds = {"slap": slap.grid(emb, records, test_rows)}
    if frozen:
        say(f"SLAP E_V frozen ({frozen})")
        methods["slap_ev_frozen"] = Slap.load(frozen)
        preds["slap_ev_frozen"] = methods["slap_ev_frozen"].grid(emb, records, test_rows)
        report["frozen_run"] = os.path.abspath(frozen)
    clip_path = clip or config.clip.init
    say(f"CLIP-NN with the pretrained CLIP {clip_path!r}")
    try:
        clip_nn = ClipNN(clip_path, model_lib.compute_dtype(config))
    except Exception as e:  # noqa: BLE001 -- named in the error raised
        raise EvalError(f"CLIP-NN: {e}") from e
    methods["clip_nn"] = clip_nn
    preds["clip_nn"] = clip_nn.grid(emb, records, test_rows)
    report["clip"] = clip_path

    # --- the sections -----------------------------------------------------------
    ctx = Context(
        workdir=workdir,
        config=config,
        records=records,
        emb=emb,
        selection=selection,
        test_rows=test_rows,
        seed=seed,
        methods=methods,
        preds=preds,
        finetune_dir=finetune,
        ground_truth=ground_truth,
        say=say,
        modes_dir=modes,
    )
    for section in sections:
        report.update(section.compute(ctx, report))
    say("plots")
    plots = {}
    for section in sections:
        plots.update(section.plot(ctx, report))
    report["plots"] = plots
    report["seconds"] = round(time.time() - t0, 1)

    report = jsonable(report)
    name = "report" if only is None else "report_" + "+".join(section_name(s) for s in sections)
    if only is not None:
        report["sections"] = [section_name(s) for s in sections]
    files.atomic_write_text(os.path.join(workdir, f"{name}.json"), json.dumps(report, indent=2))
    files.atomic_write_text(os.path.join(workdir, f"{name}.md"), render_markdown(report, sections))
    say(f"report: {os.path.join(workdir, name + '.md')}")
    return report


def jsonable(x):
    """The report with numpy scalars as Python numbers, tuples as lists and NaN/inf as None."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        return None if not np.isfinite(x) else float(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def render_markdown(r: dict, sections=SECTIONS) -> str:
    """report.md from the report dict: a header, then every section's part."""
    out = [
        f"# SLAP evaluation: {os.path.basename(r['run'])}",
        "",
        f"- run: `{r['run']}`"
        + (f"; E_V-frozen run: `{r['frozen_run']}`" if "frozen_run" in r else ""),
        f"- data: `{r['data_dir']}`; test kitchens: {', '.join(r['test_kitchens'])}",
        f"- CLIP-NN uses the pretrained CLIP `{r['clip']}`",
        "",
    ]
    for section in sections:
        out += section.markdown(r)
    out += [f"Evaluation took {r['seconds']:.0f} s.", ""]
    return "\n".join(out)
