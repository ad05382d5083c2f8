"""What this machine runs: the CPU model, torch's CPU kernel capability, threads and whether bf16 is native.

``machine_info()`` is recorded in every metrics and benchmark JSON, so a number always says where it came
from. ``cpu_bf16_native()`` decides what ``precision="auto"`` means on a CPU: bf16 only where both torch's
vectorised kernels and oneDNN's matmuls really run it in hardware. A CPU that has AMX but runs with
``ATEN_CPU_CAPABILITY=avx2`` or ``ONEDNN_MAX_CPU_ISA=AVX2`` (the AVX2-only box, emulated) emulates bf16,
which is slower than fp32 and rounds differently, so "auto" picks fp32 there.
"""

from __future__ import annotations

import functools
import os
import platform

import torch

#: oneDNN ISA caps (ONEDNN_MAX_CPU_ISA / DNNL_MAX_CPU_ISA) under which bf16 matmuls still run in hardware.
_ONEDNN_BF16_ISAS = ("AVX512_CORE_BF16", "AVX512_CORE_FP16", "AVX512_CORE_AMX", "AVX10", "ALL", "DEFAULT")


@functools.cache
def cpu_model() -> str:
    """The CPU's model name (from /proc/cpuinfo where it exists, else the platform's processor string)."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_capability() -> str:
    """torch's CPU kernel capability as dispatched in this process ("AVX512", "AVX2", "DEFAULT", ...)."""
    return str(torch.backends.cpu.get_cpu_capability())


def onednn_isa_cap() -> str | None:
    """The oneDNN ISA cap set in the environment, upper case, or None."""
    value = os.environ.get("ONEDNN_MAX_CPU_ISA") or os.environ.get("DNNL_MAX_CPU_ISA")
    return value.strip().upper() if value else None


@functools.cache
def cpu_bf16_native() -> bool:
    """Whether bf16 matmuls run natively on this CPU in this process (AMX or AVX512-BF16 hardware, torch
    dispatching AVX512 kernels, and no oneDNN ISA cap below bf16)."""
    hardware = any(
        bool(getattr(torch.cpu, name, lambda: False)())
        for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    )
    if not hardware or cpu_capability() not in ("AVX512", "AMX", "AVX512_BF16"):
        return False
    cap = onednn_isa_cap()
    return cap is None or cap.startswith(_ONEDNN_BF16_ISAS)


def machine_info(precision: str | None = None) -> dict[str, object]:
    """Where a measurement ran: CPU model, torch's capability, oneDNN cap, threads, precision, torch version."""
    info: dict[str, object] = {
        "cpu_model": cpu_model(),
        "cpu_capability": cpu_capability(),
        "onednn_max_cpu_isa": onednn_isa_cap(),
        "bf16_native": cpu_bf16_native(),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
    }
    if torch.cuda.is_available():
        info["cuda_device"] = torch.cuda.get_device_name()
    if precision is not None:
        info["precision"] = precision
    return info
