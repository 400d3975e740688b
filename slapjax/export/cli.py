"""`python -m slapjax export`: a trained run -> an export folder for the PyTorch service.

    python -m slapjax export --exp smoke [--step 40]          # runs/smoke -> runs/smoke/export
    python -m slapjax export --workdir RUN --out FOLDER [--step N] [--no-verify]
        [--format torch|onnx|both]
    make export EXP=smoke [STEP=40]

--format torch (the default) writes the PyTorch/transformers folder; onnx writes the ONNX
graphs (onnx/image.onnx, onnx/text.onnx, made by PyTorch's ONNX exporter and checked with
onnx.checker) instead of the torch weights, for onnxruntime (`python -m slapjax predict
--backend onnxruntime`, `python -m slapjax.export.serve --backend onnxruntime`) or TensorRT;
both writes both.

The new folder is checked against the JAX model with the torch predictor (and, for onnx and
both, with the onnxruntime predictor) before it replaces anything (skip with --no-verify);
see `slapjax.export.writer`. The checkpoint is verified against its checksums first: a
damaged newest step is named and the newest intact one exported; a damaged `--step` or
frozen/ is one line of error.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m slapjax export",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--exp", default=None, help="experiment name: the run is runs/<exp>")
    parser.add_argument("--workdir", default=None, help="run folder (overrides --exp)")
    parser.add_argument("--out", default=None, help="export folder (default: <workdir>/export)")
    parser.add_argument("--step", type=int, default=None, help="checkpoint step (default: last)")
    parser.add_argument(
        "--no-verify",
        dest="verify",
        action="store_false",
        help="skip the check of the new folder against JAX",
    )
    parser.add_argument(
        "--format",
        default="torch",
        choices=("torch", "onnx", "both"),
        help="torch: the PyTorch folder (default); onnx: the ONNX graphs; both",
    )
    args = parser.parse_args(argv)
    if args.workdir is None and args.exp is None:
        parser.error("give --workdir RUN or --exp NAME")
    workdir = args.workdir or os.path.join("runs", args.exp)
    out = args.out or os.path.join(workdir, "export")

    import transformers

    from slapjax import files
    from slapjax.export import writer

    transformers.utils.logging.disable_progress_bar()  # the weight-loading bar of the check

    try:
        # A full disk (or quota, read-only, I/O error) in any writer's form is one line naming
        # the folder; the export is built in a temporary sibling, removed on failure.
        with files.writing(out, "writing the export"):
            summary = writer.export_run(
                workdir, out, args.step, check=args.verify, format=args.format
            )
    except writer.ExportError as e:  # a damaged checkpoint included: the message names it
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # e.g. an --out that cannot be written; the error names the file
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"exported {workdir} step {summary['step']} to {summary['folder']}")
    for name, size in summary["files"].items():
        print(f"  {name:<28} {size / 1e6:10.3f} MB")
    if summary["max_abs_diff"] is not None:
        print("torch vs JAX, max |diff|: " + json.dumps(summary["max_abs_diff"]))
    if summary.get("onnx_max_abs_diff") is not None:
        print("onnxruntime vs JAX, max |diff|: " + json.dumps(summary["onnx_max_abs_diff"]))
    if "onnx_exporter" in summary:
        print("ONNX graphs by " + json.dumps(summary["onnx_exporter"]))
    return 0
