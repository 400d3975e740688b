"""benchmarks.compile_breakdown reads XLA:CPU's compile timers from its log."""

import pytest

from benchmarks import compile_breakdown

LOG = """\
I1216 15:08:23.287934 1 cpu_compiler.cc:1269] Running HLO passes on [jit_stage] for CPU time: 1.97 ms (1973 us)
I1216 15:08:23.293432 1 cpu_compiler.cc:2094] Compiling [jit_stage] for CPU using JIT time: 5.49 ms (5489 us)
I1216 15:08:32.221161 1 cpu_compiler.cc:1269] Running HLO passes on [jit_update] for CPU time: 3.09 s (3092488 us)
I1216 15:08:33.785654 1 thunk_emitter.cc:856] Reusing kernel: multiply_add_fusion.48 for fusion: multiply_add_fusion.1216
I1216 15:08:33.785700 1 thunk_emitter.cc:856] Reusing kernel: wrapped_broadcast.75 for fusion: wrapped_broadcast.74
I1216 15:08:34.188883 1 cpu_compiler.cc:1215] CpuCompiler - Running LLVM verifier time: 10 us (10 us)
I1216 15:08:36.245376 1 cpu_compiler.cc:2094] Compiling [jit_update] for CPU using JIT time: 402 ms (402322 us)
"""  # noqa: E501


def test_parse_log_takes_the_update_modules_timers_not_other_modules():
    figures = compile_breakdown.parse_log(LOG)
    assert figures == {
        "hlo_passes_s": pytest.approx(3.09),
        "codegen_s": pytest.approx(0.402),
        "kernels_reused": 2,
        "kernels_compiled": 1,
    }
    assert compile_breakdown.parse_log(LOG, "jit_stage")["hlo_passes_s"] == pytest.approx(1.97e-3)


def test_parse_log_refuses_a_log_without_the_timers():
    with pytest.raises(ValueError, match=r"no XLA:CPU timers for \[jit_update\]"):
        compile_breakdown.parse_log(LOG.replace("Running HLO passes", "Ran"))
