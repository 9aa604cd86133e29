"""What machine a figure was measured on: CPU model, its vector ISA, threads, torch build, GPU.

Speed figures from an AVX2-only laptop, an AVX-512 Xeon and an AMX Xeon differ 2-4x on the same code, so
every benchmark line carries :func:`machine_info` and figures from different machines are never mixed.
"""

from __future__ import annotations

import os
import platform
from functools import lru_cache

import torch

__all__ = ["machine_info", "cpu_isa"]

# /proc/cpuinfo flag -> the name we report (the ISA levels that decide which fast path pays)
_ISA_FLAGS = (("avx2", "avx2"), ("fma", "fma"), ("avx512f", "avx512f"), ("avx512_vnni", "avx512_vnni"),
              ("avx512_bf16", "avx512_bf16"), ("amx_tile", "amx"), ("amx_bf16", "amx_bf16"))


@lru_cache(maxsize=1)
def _cpuinfo() -> tuple[str, frozenset[str]]:
    model, flags = platform.processor() or platform.machine(), frozenset()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and model in ("", platform.machine(), platform.processor()):
                    model = value.strip()
                elif key in ("flags", "Features") and not flags:
                    flags = frozenset(value.split())
    except OSError:
        pass
    return model, flags


def cpu_isa() -> list[str]:
    """The vector ISA extensions of this CPU that matter here (subset of avx2, fma, avx512f, avx512_vnni,
    avx512_bf16, amx, amx_bf16), in that order; empty where /proc/cpuinfo is unreadable (non-Linux)."""
    _, flags = _cpuinfo()
    return [name for flag, name in _ISA_FLAGS if flag in flags]


def machine_info() -> dict[str, object]:
    """A flat dict for every benchmark JSON line: cpu_model, cpu_isa (list), cpu_count, torch_threads,
    torch (version), and cuda_device (name, or None)."""
    model, _ = _cpuinfo()
    return {
        "cpu_model": model,
        "cpu_isa": cpu_isa(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "cuda_device": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }
