"""The machine a bench runs on: CPU model and the ISA flags that decide the fast paths (printed by every bench,
since the CPU differs from session to session)."""

from __future__ import annotations

from pathlib import Path

#: the flags that matter here: vector width, int8 dot products, bf16/fp16, AMX tiles
ISA = ("avx2", "fma", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni", "avx512_bf16", "avx512_fp16",
       "amx_tile", "amx_int8", "amx_bf16")


def cpu_info() -> tuple[str, list[str]]:
    """CPU model name and the ISA flags of :data:`ISA` it has."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        model = next(x.split(":", 1)[1].strip() for x in lines if x.startswith("model name"))
        flags = set(next(x.split(":", 1)[1].split() for x in lines if x.startswith("flags")))
    except (OSError, StopIteration):
        import platform

        return platform.processor() or platform.machine(), []
    return model, [f for f in ISA if f in flags]


def cpu() -> str:
    """``"<model>; <flags>"`` for a bench's header line."""
    model, flags = cpu_info()
    return f"{model}; {', '.join(flags)}" if flags else model
