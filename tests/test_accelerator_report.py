"""benchmarks.accelerator's report: every field filled from a measurement, projections named."""

import json
import math

from benchmarks import accelerator

FAKE = {
    "device_kind": "NVIDIA H100 80GB HBM3",
    "platform": "gpu",
    "peak": accelerator.device_peak("NVIDIA H100 80GB HBM3"),
    "runs": [
        {
            "preset": "vit_b32",
            "dtype": dtype,
            "batch": 256,
            "compile_s": 30.0,
            "flops": 256 * 27e9,
            "step_s": step_s,
            "feed_s": {"device": step_s * 1.01, "host": step_s * 1.05, "none": step_s * 3},
            "decode_s": 2.0,
            **{f"batch_s_{m}": 1e-3 for m in ("device", "host", "none")},
            "examples": 768,
        }
        for dtype, step_s in (("bfloat16", 0.02), ("float32", 0.05))
    ],
}


def leaves(tree):
    if isinstance(tree, dict):
        for v in tree.values():
            yield from leaves(v)
    else:
        yield tree


def test_peaks_by_device_kind():
    assert accelerator.device_peak("NVIDIA H100 80GB HBM3")["card"] == "H100 SXM"
    assert accelerator.device_peak("NVIDIA H100 PCIe")["card"] == "H100 PCIe"
    assert accelerator.device_peak("TPU v5 lite")["card"] == "TPU v5e"
    assert accelerator.device_peak("TPU v5p")["card"] == "TPU v5p"
    assert accelerator.device_peak("Tesla V100-SXM2-16GB")["card"].startswith("V100")
    assert accelerator.device_peak("some new card") is None


def test_report_fills_every_field_and_names_the_projection():
    rep = accelerator.build_report(FAKE)
    json.dumps(rep)  # the JSON written as is
    for run in rep["runs"]:
        for key in (
            "images_per_s", "flop_per_s", "of_peak", "flops_per_image", "feed_ratio",
            "projected_measured_s", "projected_at_40pct_s", "compile_s",
        ):  # fmt: skip
            assert key in run, key
        values = list(leaves(run))
        assert all(v is not None for v in values)
        assert all(math.isfinite(v) and v > 0 for v in values if isinstance(v, float))
        assert set(run["feed_ratio"]) == {"device", "host", "none"}
    bf16 = rep["runs"][0]
    assert math.isclose(bf16["images_per_s"], 256 / 0.02)
    assert math.isclose(bf16["projected_measured_s"][8000], 150 * 8000 / (256 / 0.02))
    at_40 = bf16["projected_at_40pct_s"]["H100 SXM"][8000]
    assert math.isclose(at_40, 150 * 8000 * 27e9 / (0.4 * 989e12))
    text = accelerator.markdown(rep)
    projected = [line for line in text.splitlines() if "projected" in line.lower()]
    assert any("150 epochs on H100 SXM" in line and accelerator.hms(at_40) in line
               for line in projected)  # fmt: skip
    assert accelerator.hms(bf16["projected_measured_s"][8000]) in text
