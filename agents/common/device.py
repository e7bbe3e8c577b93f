"""Which device the agents run on, what its CPU is, and whether it has fast bfloat16 matmuls."""

from __future__ import annotations

import ctypes
import platform
import re

import torch

CPU_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16", "amx_fp16")
"""The CPU feature flags that decide the matmul kernels (AVX-512, and AMX tiles for bf16)."""


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``"auto"`` gives CUDA when present, else CPU; anything else goes to ``torch.device``. A CUDA
    device on a machine without one is an error that says so (not a failure at the first update)."""
    if isinstance(device, torch.device):
        resolved = device
    elif device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        try:
            resolved = torch.device(device)
        except RuntimeError as err:
            raise ValueError(f"unknown device {device!r} ({err}); use auto, cpu, cuda or cuda:N") from None
    if resolved.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"device {str(resolved)!r} was asked for, but torch sees no CUDA GPU here "
                f"(torch {torch.__version__}, CUDA build: {torch.version.cuda is not None}); "
                "use --device cpu or auto"
            )
        if resolved.index is not None and resolved.index >= torch.cuda.device_count():
            raise ValueError(
                f"device {str(resolved)!r} does not exist: there are {torch.cuda.device_count()} GPU(s)"
            )
    return resolved


def _cpuinfo() -> str | None:
    """Linux's ``/proc/cpuinfo``, or None where there is none."""
    try:
        with open("/proc/cpuinfo") as fh:
            return fh.read()
    except OSError:
        return None


def cpu_features() -> tuple[str, list[str]]:
    """The CPU's model name and which of :data:`CPU_FLAGS` it has (read from Linux's ``/proc/cpuinfo``;
    elsewhere the platform's processor name and no flags)."""
    info = _cpuinfo()
    if info is None:
        return platform.processor() or platform.machine() or "unknown CPU", []
    name = re.search(r"^model name\s*:\s*(.+)$", info, re.M)
    flags = re.search(r"^flags\s*:\s*(.+)$", info, re.M)
    have = set(flags.group(1).split()) if flags else set()
    return (name.group(1).strip() if name else "unknown CPU"), [f for f in CPU_FLAGS if f in have]


def cpu_id() -> str | None:
    """The CPU's vendor, family and model numbers from Linux's ``/proc/cpuinfo``, e.g. ``AuthenticAMD
    family 25 model 1`` (a Zen 3 EPYC; family 23 model 1 is a first-generation Zen): model names such
    as ``AMD EPYC`` do not say the generation, which moves an update's speed 2.6x here. None elsewhere."""
    info = _cpuinfo()
    if info is None:
        return None
    fields = [re.search(rf"^{key}\s*:\s*(\S+)", info, re.M) for key in ("vendor_id", "cpu family", "model")]
    if not all(fields):
        return None
    vendor, family, model = (m.group(1) for m in fields if m)
    return f"{vendor} family {family} model {model}"


def fast_bf16(device: torch.device) -> bool:
    """Whether ``device`` has fast bfloat16 matmuls: a CPU with AMX tiles, or a CUDA GPU with bf16."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type == "cpu":
        probe = getattr(torch.cpu, "_is_amx_tile_supported", None)
        return bool(probe()) if probe is not None else False
    return False


def runtime_info(device: torch.device, bf16: bool) -> dict[str, object]:
    """What a run's numbers depend on beyond its config: the device, the precision its updates ran in
    (``bf16=None`` resolves per machine), torch and its thread count, and the CPU's model name, matmul
    flags and family and model numbers (:func:`cpu_id`), or the GPU's name. Recorded in a run's
    ``config.json`` and checkpoint."""
    info: dict[str, object] = {
        "device": str(device),
        "precision": "bf16 autocast" if bf16 else "fp32",
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
    }
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    else:
        info["cpu"], info["cpu_features"] = cpu_features()
        info["cpu_id"] = cpu_id()
    return info


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameter numbers (malloc.h)
_allocator_kept: bool | None = None


def keep_freed_memory() -> bool:
    """Let this process's C allocator keep freed blocks of up to 32 MiB for reuse (glibc only; once per
    process; returns whether it applies).

    An update allocates and frees the same few-MiB activation buffers every step. By default glibc
    serves blocks above its adaptive threshold with fresh ``mmap`` pages and hands freed memory at the
    top of the heap back to the kernel, so each update page-faults its buffers in again: a few thousand
    faults per MT10 update here, about 5 % of its time (benchmarks/bench_updates.py prints the count).
    Raising the mmap and trim thresholds makes the heap keep them. It changes no numbers, only when
    memory is returned to the system; ``malloc_trim(0)`` from ctypes gives it back on demand."""
    global _allocator_kept
    if _allocator_kept is None:
        _allocator_kept = False
        try:
            libc = ctypes.CDLL(None)
            mallopt = libc.mallopt
        except (OSError, AttributeError, TypeError):  # no C library with mallopt (macOS, Windows)
            return False
        kept = mallopt(_M_MMAP_THRESHOLD, 32 << 20) == 1
        _allocator_kept = kept and mallopt(_M_TRIM_THRESHOLD, 256 << 20) == 1
    return _allocator_kept
