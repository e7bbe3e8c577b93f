"""Devices and the process allocator: device names resolve or fail with the fix named; after
``keep_freed_memory`` a freed multi-MiB buffer is reused instead of being page-faulted in again."""

from __future__ import annotations

import platform
import re
import resource

import pytest
import torch

from agents.common.device import CPU_FLAGS, cpu_features, cpu_id, fast_bf16, keep_freed_memory, resolve_device


def test_devices_resolve_and_a_missing_gpu_is_a_clear_error() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="use auto, cpu, cuda"):
        resolve_device("gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="--device cpu"):
            resolve_device("cuda")
    assert isinstance(fast_bf16(torch.device("cpu")), bool)


def test_cpu_features_agree_with_torchs_own_probes() -> None:
    name, flags = cpu_features()
    assert isinstance(name, str) and name and set(flags) <= set(CPU_FLAGS)
    if platform.system() == "Linux" and platform.machine() == "x86_64":
        assert ("avx2" in flags) == torch.cpu._is_avx2_supported()
        assert ("amx_tile" in flags) == torch.cpu._is_amx_tile_supported()


def test_cpu_id_names_the_generation_the_model_name_does_not() -> None:
    try:
        with open("/proc/cpuinfo") as fh:
            info = fh.read()
    except OSError:
        assert cpu_id() is None
        return
    family = re.search(r"^cpu family\s*:\s*(\d+)", info, re.M)
    if family is None:  # an ARM or POWER Linux: no x86 family numbers to record
        assert cpu_id() is None
        return
    ident = cpu_id()
    assert ident is not None and re.fullmatch(r"\S+ family \d+ model \d+", ident)
    assert f" family {family.group(1)} " in ident


def _faults_of_fresh_buffers(n: int = 20) -> int:
    """Minor page faults of allocating, writing and freeing an 8 MiB tensor ``n`` times."""
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(n):
        torch.empty(2 << 20).fill_(1.0)
        torch.empty(2 << 20).fill_(2.0)  # a second one, so the first is not simply kept at the top
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt tuning is glibc's")
def test_freed_buffers_are_reused_after_keep_freed_memory() -> None:
    assert keep_freed_memory() and keep_freed_memory()  # once per process, then a no-op
    # the heap grows to its working set once (in an xdist worker after other tests that can take more
    # than one round: one 8 MiB growth is 2,048 faults)
    _faults_of_fresh_buffers(5)
    # 40 fresh 8 MiB buffers would be 80,000 faults of 4 KiB pages if the memory went back each time
    assert _faults_of_fresh_buffers() < 200
