"""What the benchmarks print about the machine they ran on (their figures depend on it)."""

from __future__ import annotations

import os
import re


def cpu_description() -> str:
    """CPU model, logical CPUs and the vector extensions that matter here, e.g. ``AMD EPYC x2 (avx2)``."""
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
    except OSError:
        return f"unknown CPU x{os.cpu_count()}"
    names = [line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("model name")]
    features = [f for f in ("avx2", "avx512f", "amx_tile") if f" {f}" in text]
    family = re.search(r"^cpu family\s*:\s*(\d+)\s*$.*?^model\s*:\s*(\d+)", text, re.M | re.S)
    ident = f", family {family.group(1)} model {family.group(2)}" if family else ""
    name = (names[0] if names else "unknown CPU") + ident
    return f"{name} x{os.cpu_count()} ({', '.join(features) or 'no AVX2'})"
