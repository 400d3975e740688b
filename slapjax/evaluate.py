"""Evaluating a trained SLAP run: every measurement of the paper's Sec. IV-V.

    make eval EXP=synthetic
    python -m slapjax eval --exp synthetic [--workdir runs/synthetic] \
        [--frozen runs/synthetic_ev_frozen] [--finetune runs/synthetic_ft] \
        [--modes runs/synthetic_modes] [--only localization ...]

writes `report.md`, `report.json` and PNG plots into the run's workdir
(`--only SECTION ...`: those sections alone, into report_<sections>.json/.md;
`--only localization` is Table I with the novel-view cells, in under a minute
on the demo's run). The
run's own `config.json` says which data, kitchens and pretrained CLIP it used;
`--frozen` (default `<workdir>_ev_frozen`) is the E_V-frozen ablation run and
`--finetune` (default `<workdir>_ft`) a folder of per-scene fine-tuning runs
(any run below it whose `init_from` is set; its `data.takes` is the
demonstration and `model.train_vision` tells head-only from all). `--modes`
(default `<workdir>_modes`) is a mixture run (`model.modes` > 1) that the
section on tasks done in more than one place compares with this run.

Sets and rules (each also stated in the report):

* Test kitchens: the kitchens the run trained on (`data.kitchens`, minus
  `data.exclude_kitchens`). Pairs fall in the paper's three cells by the
  dataset's splits: unseen image (the take's held-out block) x unseen task,
  seen image x unseen task, unseen image x seen task.
* Affordance grounding: every held-out still image of a test kitchen whose frame has
  an active task, in a take with at least three tasks. Three tasks of the take
  are drawn (the active one and two others, seeded by the record index, order
  shuffled). SLAP answers the task whose predicted region is nearest the
  viewer: the smallest d_F between the predicted region and a point region at
  the viewer (mu = 0 in the ego frame, sigma = 0), i.e. sqrt(|mu|^2 + 2 sigma^2).
  CLIP-NN answers the highest cosine similarity between the image's pretrained
  CLIP embedding and the task's text embedding. The same rule applied to the
  true regions is reported as the ceiling the rule allows.
* Task localization: d_F of every pair in a cell (the three over still frames,
  the paper's images); the per-kitchen table is
  mean +- std over pairs; the paired t-test (scipy.stats.ttest_rel) is across
  the unseen tasks of the test kitchens, each task's d_F averaged over the
  held-out images of its take. Two more cells score the views a robot has
  (`novel_view_seen_task`, `novel_view_unseen_task`; `evaluators.novel_views`):
  robot views rendered anywhere on the free floor of each test kitchen (the
  synthetic kitchens), else a real dataset's held-out moving frames; the
  report names the source.
* Rephrasing stability: for every (held-out image, unseen task) pair, the
  task's description and rephrasings are predicted; the spread is the RMS
  horizontal distance of the predicted positions to their mean,
  sqrt(var_x + var_y); the table is its mean over pairs.
* Tasks done in more than one place (`evaluators.modes`): on the test pairs
  whose task has more than one true mode (`target_modes`), MW2 to the true
  mixture, coverage of the true modes, the dead-mean rate, and a paired t-test
  over tasks of the mixture run against this one; on the single-mode pairs,
  Table I's cells for both runs and the relative change.
* Per-scene fine-tuning: for each demonstration take, its kitchen's pairs of
  (a) the demonstration's unseen tasks on all of its images (the paper's
  Table III: same activity, tasks not in the demonstration's training pairs)
  and (b) every task of the kitchen's other takes on their images (other
  activities of the same kitchen).

Each measurement is one module of `slapjax.evaluators` (its computation, its
figure and its part of report.md); this module is the command and re-exports
`evaluate` and the metric functions.
"""

from __future__ import annotations

import argparse
import os
import sys

from slapjax.evaluators.common import (
    CELL_TITLES,
    CELLS,
    METHOD_COLOURS,
    METHOD_LABELS,
    accuracy_summary,
    cell_masks,
    fmt_stat,
    group_summaries,
    markdown_table,
    paired_test,
    per_task_means,
    summary,
    viewer_distance,
)
from slapjax.evaluators.finetune import FT_METHODS, POOLED, finetune_runs, finetune_table
from slapjax.evaluators.grounding import choose, draw_candidates
from slapjax.evaluators.methods import ClipNN, Prediction, Slap, d_f
from slapjax.evaluators.records import Embeddings, EvalError, Records
from slapjax.evaluators.rephrasing import phrase_spread
from slapjax.evaluators.report import SECTION_NAMES, evaluate, render_markdown
from slapjax.regions import frechet_distance_np as frechet

__all__ = [
    "CELLS",
    "CELL_TITLES",
    "FT_METHODS",
    "METHOD_COLOURS",
    "METHOD_LABELS",
    "POOLED",
    "ClipNN",
    "Embeddings",
    "EvalError",
    "Prediction",
    "Records",
    "Slap",
    "accuracy_summary",
    "cell_masks",
    "choose",
    "d_f",
    "draw_candidates",
    "evaluate",
    "finetune_runs",
    "finetune_table",
    "fmt_stat",
    "frechet",
    "group_summaries",
    "main",
    "markdown_table",
    "paired_test",
    "per_task_means",
    "phrase_spread",
    "render_markdown",
    "summary",
    "viewer_distance",
]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m slapjax eval",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--exp", default="synthetic", help="experiment name (workdir runs/<exp>)")
    parser.add_argument("--workdir", default=None, help="run folder (default: runs/<exp>)")
    parser.add_argument(
        "--frozen",
        default=None,
        help="E_V-frozen run (default: <workdir>_ev_frozen if it exists; 'none': skip)",
    )
    parser.add_argument(
        "--finetune",
        default=None,
        help="folder of fine-tuning runs (default: <workdir>_ft if it exists; 'none': skip)",
    )
    parser.add_argument(
        "--modes",
        default=None,
        help="mixture run, model.modes > 1 (default: <workdir>_modes if it exists; 'none': skip)",
    )
    parser.add_argument(
        "--clip", default=None, help="pretrained CLIP for CLIP-NN (default: the run's clip.init)"
    )
    parser.add_argument("--ground-truth", default=None, help="synth_ground_truth.json for the maps")
    parser.add_argument("--data", default=None, help="TFDS dir (default: the run's data.dir)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the grounding draws")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument(
        "--only",
        nargs="+",
        default=None,
        choices=SECTION_NAMES,
        metavar="SECTION",
        help="run only these sections (e.g. localization: Table I with the novel-view cells) "
        "and write report_<sections>.json/.md, leaving report.json as it is; "
        f"sections: {', '.join(SECTION_NAMES)}",
    )
    args = parser.parse_args(argv)
    workdir = (args.workdir or os.path.join("runs", args.exp)).rstrip("/")

    def default(flag, suffix):
        if flag == "none":
            return None
        if flag:
            return flag
        return workdir + suffix if os.path.exists(workdir + suffix) else None

    try:
        evaluate(
            workdir,
            frozen=default(args.frozen, "_ev_frozen"),
            finetune=default(args.finetune, "_ft"),
            modes=default(args.modes, "_modes"),
            clip=args.clip,
            ground_truth=args.ground_truth,
            data_dir=args.data,
            seed=args.seed,
            batch_size=args.batch_size,
            only=args.only,
        )
    except (EvalError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0
