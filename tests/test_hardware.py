"""fsd.ops.hardware: "auto" precision never picks an emulated bf16 path; machine facts for every JSON."""

from __future__ import annotations

import os
import subprocess
import sys

import torch

from fsd.ops.hardware import cpu_bf16_native, machine_info


def _bf16_native_under(env: dict[str, str]) -> str:
    code = "from fsd.ops.hardware import cpu_bf16_native; print(cpu_bf16_native())"
    out = subprocess.run(
        [sys.executable, "-c", code], env={**os.environ, **env}, capture_output=True, text=True, check=True
    )
    return out.stdout.strip()


def test_emulated_isas_never_count_as_native_bf16():
    # the AVX2-only box, emulated on any CPU: bf16 there is emulated, so "auto" must pick fp32
    assert _bf16_native_under({"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2"}) == "False"
    assert _bf16_native_under({"ATEN_CPU_CAPABILITY": "default", "ONEDNN_MAX_CPU_ISA": "SSE41"}) == "False"
    # torch's kernels capped alone, or oneDNN's alone, is enough to rule bf16 out
    assert _bf16_native_under({"ATEN_CPU_CAPABILITY": "avx2"}) == "False"
    env = {k: v for k, v in os.environ.items() if k != "ATEN_CPU_CAPABILITY"}
    out = subprocess.run(
        [sys.executable, "-c", "from fsd.ops.hardware import cpu_bf16_native; print(cpu_bf16_native())"],
        env={**env, "ONEDNN_MAX_CPU_ISA": "AVX512_CORE"},
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.strip() == "False"


def test_auto_precision_follows_the_native_check():
    from fsd.model.fsd import resolved_precision

    expected = "bf16" if cpu_bf16_native() else "fp32"
    assert resolved_precision("auto", torch.device("cpu")) == expected
    assert resolved_precision("fp32", torch.device("cpu")) == "fp32"


def test_machine_info_names_cpu_capability_threads_precision_and_torch():
    info = machine_info("fp32")
    assert info["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert info["threads"] == torch.get_num_threads()
    assert info["torch"] == torch.__version__
    assert info["precision"] == "fp32"
    assert isinstance(info["cpu_model"], str) and info["cpu_model"]
