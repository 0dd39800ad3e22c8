"""Which autocast dtype a run trains in, and whether this CPU multiplies bf16 natively."""

from pathlib import Path

import torch

CPUINFO = Path("/proc/cpuinfo")
PRECISIONS = ("fp32", "bf16", "auto")


def resolve_precision(
    precision: str, device: torch.device, cpuinfo: Path = CPUINFO
) -> torch.dtype | None:
    """The autocast dtype for ``precision`` (``fp32``, ``bf16`` or ``auto``); None = fp32.

    ``auto`` is bf16 on CUDA and on CPUs whose ``cpuinfo`` flags say bf16 matmul."""
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be fp32, bf16 or auto, got {precision!r}")
    if device.type == "cuda":
        return torch.bfloat16
    return torch.bfloat16 if cpu_has_bf16_matmul(cpuinfo) else None


def cpu_has_bf16_matmul(cpuinfo: Path = CPUINFO) -> bool:
    """Whether the CPU multiplies bf16 natively (Linux flags ``avx512_bf16`` or ``amx_bf16``;
    False where unreadable).

    ``torch.backends.cpu.get_cpu_capability()`` names only the vector width ("AVX512"), which
    does not tell. On this project's 2-core machines bf16 autocast trained 1.7x faster than fp32
    on AVX512-BF16 (AMD EPYC; benchmarks/train_precision.py) and, by an earlier session's
    measurement, about 2.3x on AMX (Intel).
    """
    try:
        text = cpuinfo.read_text()
    except OSError:
        return False
    flags = {
        flag
        for line in text.splitlines()
        if line.startswith("flags")
        for flag in line.split(":", 1)[1].split()
    }
    return bool(flags & {"avx512_bf16", "amx_bf16"})
