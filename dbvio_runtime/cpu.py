"""What this CPU can do: feature flags, the kernels they select, physical cores.

Why one module: the fastest correct path differs per CPU (int8 dot products with or without
VNNI/AMX, native bf16 or emulated), so the runtime's choices, the optimised-graph cache key,
the training precision and every benchmark record read the same facts from here.  Linux reads
``/proc/cpuinfo``; elsewhere the flags are empty and every choice falls back to the portable one.
"""

from __future__ import annotations

import functools
import os
import platform

#: int8 dot-product instructions: u8 x s8 sums without a saturating 16-bit intermediate
INT8_DOT_FLAGS = frozenset({"avx512_vnni", "avx_vnni", "amx_int8", "asimddp"})
#: native bf16 arithmetic (x86 AMX / AVX-512 BF16, Arm BF16)
BF16_FLAGS = frozenset({"amx_bf16", "avx512_bf16", "bf16"})
#: the flags worth printing beside a benchmark figure
REPORTED_FLAGS = ("avx2", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16", "amx_int8",
                  "amx_tile", "avx512_fp16", "asimddp", "bf16", "sve")


def _cpuinfo() -> str:
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            return f.read()
    except OSError:
        return ""


@functools.lru_cache(maxsize=1)
def cpu_flags() -> frozenset[str]:
    """The feature flags of the first CPU (``flags`` on x86, ``Features`` on Arm); empty if unknown."""
    for line in _cpuinfo().splitlines():
        if line.startswith(("flags", "Features")):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


def cpu_model() -> str:
    """``model name`` from /proc/cpuinfo, else what :func:`platform.processor` says."""
    for line in _cpuinfo().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def cpu_signature() -> str:
    """Architecture plus every feature flag: what decides the kernels a library dispatches to."""
    return f"{platform.machine()}|{' '.join(sorted(cpu_flags())) or platform.processor()}"


def reported_flags() -> list[str]:
    """The kernel-deciding flags present here, for benchmark records and logs."""
    flags = cpu_flags()
    return [f for f in REPORTED_FLAGS if f in flags]


def has_int8_dot() -> bool:
    """Whether int8 GEMMs run on VNNI/AMX/Arm dot products (no 16-bit saturation, ~2-4x faster)."""
    return bool(cpu_flags() & INT8_DOT_FLAGS)


def has_native_bf16() -> bool:
    """Whether bf16 autocast runs natively; without it bf16 is emulated and slower than fp32."""
    return bool(cpu_flags() & BF16_FLAGS)


def physical_cores() -> int:
    """Physical cores among the CPUs this process may run on (SMT siblings counted once).

    Why: onnxruntime's intra-op threads on two hyper-threads of one core compete for the same
    vector units; one thread per physical core is the fast default.  Falls back to the number of
    usable CPUs when the topology is unknown.
    """
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)
    cores = set()
    for cpu in allowed:
        base = f"/sys/devices/system/cpu/cpu{cpu}/topology"
        try:
            with open(f"{base}/core_id") as a, open(f"{base}/physical_package_id") as b:
                cores.add((b.read().strip(), a.read().strip()))
        except OSError:
            return max(1, len(allowed))
    return max(1, len(cores))
