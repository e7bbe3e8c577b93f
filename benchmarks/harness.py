"""Measurement machinery shared by the agent benchmarks (bench_updates.py, bench_train.py): what the
machine is (CPU features, the matmul kernels torch calls, load), its peak matmul rate, which dtypes an
agent's matmuls actually ran in, Stable-Baselines3's SAC as the baseline, and interleaved best-of timing.

Timing on a shared machine: every configuration runs in interleaved rounds and the fastest round counts.
Each round records wall time and, on the CPU, this process's CPU time (user + system). At one torch
thread the CPU time is the time the update needed whatever else runs on the machine (other jobs only
take the core away between rounds); the wall time is what a user with the machine to themselves sees
only when nothing else runs. Both are printed; ratios are taken within one kind.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import re
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torch.utils._python_dispatch import TorchDispatchMode

from agents.common.device import CPU_FLAGS, cpu_features, cpu_id, fast_bf16, keep_freed_memory


# -- the machine ------------------------------------------------------------------------------------
@contextlib.contextmanager
def _stdout_of_c_code() -> Iterator[list[str]]:
    """Collect what C libraries (MKL, oneDNN verbose modes) write to file descriptor 1."""
    out: list[str] = []
    libc = ctypes.CDLL(None)
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        saved = os.dup(1)
        os.dup2(tmp.fileno(), 1)
        try:
            yield out
        finally:
            libc.fflush(None)
            os.dup2(saved, 1)
            os.close(saved)
            tmp.seek(0)
            out.append(tmp.read().decode(errors="replace"))


def matmul_kernel(dtype: torch.dtype) -> str:
    """Which library runs a CPU matmul of ``dtype``: oneMKL's GEMM or oneDNN's implementation (with its
    ISA), read from their verbose output for one small matmul; else ATen's own loops."""
    a = torch.randn(96, 96).to(dtype)
    mkl = torch.backends.mkl.verbose(torch.backends.mkl.VERBOSE_ON)
    dnnl = torch.backends.mkldnn.verbose(torch.backends.mkldnn.VERBOSE_ON)
    with _stdout_of_c_code() as out, mkl, dnnl:
        a @ a
    text = out[0] if out else ""
    impl = re.search(r"primitive,exec,cpu,(?:matmul|inner_product),([^,]+)", text)
    if impl:
        return f"oneDNN {impl.group(1)}"
    gemm = re.search(r"MKL_VERBOSE (\w*GEMM\w*)\(", text)
    if gemm:
        version = re.search(r"MKL_VERBOSE (oneMKL [\d.]+(?: Update \d+)?)", text)
        return f"{version.group(1) if version else 'MKL'} {gemm.group(1)}"
    return "ATen's reference loops (no MKL or oneDNN kernel for this dtype here)"


def onednn_isa() -> str:
    """The instruction set oneDNN dispatches to on this CPU (its verbose ``isa:`` line)."""
    x, w, b = torch.randn(8, 8), torch.randn(8, 8), torch.randn(8)
    with _stdout_of_c_code() as out, torch.backends.mkldnn.verbose(torch.backends.mkldnn.VERBOSE_ON):
        torch.ops.mkldnn._linear_pointwise(x, w, b, "none", [], "")
    isa = re.search(r"info,cpu,isa:([^\n]+)", out[0] if out else "")
    return isa.group(1).strip() if isa else "unknown"


def machine_report(device: torch.device) -> list[str]:
    """Printable lines: CPU and its matmul-relevant features, torch's kernels for fp32 and bf16 matmuls,
    whether bcmdp considers bf16 fast here, the allocator setting and the load average."""
    name, flags = cpu_features()
    features = ", ".join(flags) or f"none of {CPU_FLAGS}"
    lines = [
        f"CPU: {name} ({cpu_id() or 'family not known'}), {os.cpu_count()} logical CPUs; "
        f"features: {features}",
        f"torch {torch.__version__}: ATen vector kernels {torch.backends.cpu.get_cpu_capability()}, "
        f"oneDNN ISA {onednn_isa()}",
        f"fp32 matmul: {matmul_kernel(torch.float32)}; bf16 matmul: {matmul_kernel(torch.bfloat16)}",
        f"fast bf16 (agents.common.device.fast_bf16, AMX tiles): {fast_bf16(torch.device('cpu'))}; "
        f"freed buffers kept (glibc mallopt): {keep_freed_memory()}",
    ]
    if device.type == "cuda":
        lines.append(f"GPU: {torch.cuda.get_device_name(device)}, bf16: {torch.cuda.is_bf16_supported()}")
    lines.append(f"load average (1, 5, 15 min): {load_average()}")
    return lines


def load_average() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def peak_matmul(
    dtype: torch.dtype, device: torch.device, n: int = 2048, reps: int = 5
) -> tuple[float, float]:
    """Best matmul rate of ``n^3`` products in FLOP/s: ``(wall, CPU time)`` (on a GPU both are wall)."""
    a, b = torch.randn(n, n, dtype=dtype, device=device), torch.randn(n, n, dtype=dtype, device=device)
    c = torch.empty(n, n, dtype=dtype, device=device)
    clock = Clock(device)
    for _ in range(2):
        torch.mm(a, b, out=c)
    best = Best()
    for _ in range(reps):
        with clock.time(best):
            torch.mm(a, b, out=c)
    flop = 2 * n**3
    return flop / best.wall, flop / best.cpu


# -- which dtypes the matmuls ran in ----------------------------------------------------------------
_MATMULS = {"mm", "addmm", "bmm", "baddbmm"}


class MatmulCensus(TorchDispatchMode):
    """FLOPs of every matmul (mm, addmm, bmm, baddbmm) by the dtype it ran in, as dispatched (after
    autocast): ``census.flops[torch.bfloat16]``; and each call's operands (shapes, strides, dtypes), so
    that :meth:`replay` can time the matmuls of the recorded work on their own."""

    def __init__(self) -> None:
        super().__init__()
        self.flops: dict[torch.dtype, int] = defaultdict(int)
        self.calls: list[tuple[Any, tuple, dict]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = func.overloadpacket.__name__
        if name in _MATMULS:
            a, b = args[-2], args[-1]
            m, k = a.shape[-2:]
            batch = a.shape[0] if a.dim() == 3 else 1
            self.flops[a.dtype] += 2 * batch * m * k * b.shape[-1]
            self.calls.append(
                (func, tuple(map(_Operand.of, args)), {key: _Operand.of(v) for key, v in kwargs.items()})
            )
        return func(*args, **kwargs)

    def summary(self) -> str:
        total = sum(self.flops.values()) or 1
        parts = sorted(self.flops.items(), key=lambda kv: -kv[1])
        return ", ".join(f"{str(d).removeprefix('torch.')} {100 * f / total:.0f}%" for d, f in parts)

    def replay(self, device: torch.device, rounds: int = 5) -> Best:
        """The time of the recorded matmuls on their own: each call on random operands laid out as the
        original's (same shapes, strides, dtypes), run ``rounds`` times after a warm-up, its fastest run
        counted (operands hot in cache), summed over the calls. The most the recorded work could gain
        if everything but its matmuls took no time, with the matmul library as it is."""
        total, clock = Best(0.0, 0.0), Clock(device)
        for func, args, kw in self.calls:
            args = tuple(_Operand.make(a, device) for a in args)
            kw = {k: _Operand.make(v, device) for k, v in kw.items()}
            func(*args, **kw)
            best = Best()
            for _ in range(rounds):
                with clock.time(best):
                    func(*args, **kw)
            total.wall += best.wall
            total.cpu += best.cpu
        return total


@dataclass(frozen=True)
class _Operand:
    """The layout of a tensor argument of a recorded call (anything else is kept as it is)."""

    size: tuple[int, ...]
    stride: tuple[int, ...]
    dtype: torch.dtype

    @staticmethod
    def of(x: Any) -> Any:
        return _Operand(tuple(x.shape), x.stride(), x.dtype) if isinstance(x, torch.Tensor) else x

    @staticmethod
    def make(x: Any, device: torch.device) -> Any:
        if not isinstance(x, _Operand):
            return x
        extent = 1 + sum((n - 1) * s for n, s in zip(x.size, x.stride) if n)
        base = torch.randn(extent, device=device).mul_(0.1).to(x.dtype)
        return base.as_strided(x.size, x.stride)


# -- timing -----------------------------------------------------------------------------------------
@dataclass
class Best:
    """The fastest of several timed rounds, per unit of work."""

    wall: float = float("inf")
    cpu: float = float("inf")

    def add(self, wall: float, cpu: float) -> None:
        self.wall, self.cpu = min(self.wall, wall), min(self.cpu, cpu)


@dataclass
class Clock:
    """Times a block on ``device``: wall time (after a CUDA synchronise) and this process's CPU time."""

    device: torch.device

    @contextlib.contextmanager
    def time(self, best: Best, per: int = 1) -> Iterator[None]:
        self._sync()
        wall, cpu = time.perf_counter(), time.process_time()
        yield
        self._sync()
        best.add((time.perf_counter() - wall) / per, (time.process_time() - cpu) / per)

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)


@dataclass
class Timed:
    """One configuration of an interleaved benchmark: ``run(n)`` does n units of work."""

    label: str
    run: Callable[[int], None]
    dtype: str = "fp32"
    """The precision it is meant to run in (its share of peak is taken against that dtype's peak)."""
    key: str = ""
    """What it is, for goal tables (a preset name)."""
    flops: float = 0.0
    """FLOPs per unit (0 if not counted)."""
    note: str = ""
    compile_mode: str | None = None
    """The ``torch.compile`` mode of an agent's configuration; None: eager."""
    best: Best = field(default_factory=Best)
    matmuls_alone: Best | None = None
    """The time of one unit's matmuls on their own (:meth:`MatmulCensus.replay`), if measured."""


def interleaved(
    configs: list[Timed], device: torch.device, rounds: int, per_round: int, warmup: int = 1
) -> None:
    """Time every configuration in ``rounds`` rounds of ``per_round`` units, the configurations taking
    turns within each round (so a burst of other load hits all of them alike); the fastest round counts.
    ``warmup`` untimed units each first."""
    clock = Clock(device)
    for c in configs:
        if warmup:  # run(0) is not free everywhere: SB3's train(gradient_steps=0) still logs (a warning)
            c.run(warmup)
    for _ in range(rounds):
        for c in configs:
            with clock.time(c.best, per=per_round):
                c.run(per_round)


# -- the Stable-Baselines3 baseline -----------------------------------------------------------------
class _BoxEnv(gym.Env):
    """A flat Box observation (SB3's MlpPolicy needs one); never stepped."""

    def __init__(self, obs_dim: int, act_dim: int) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (act_dim,), np.float32)

    def reset(self, *, seed=None, options=None):
        return np.zeros(self.observation_space.shape, np.float32), {}

    def step(self, action):
        return np.zeros(self.observation_space.shape, np.float32), 0.0, False, False, {}


def sb3_sac(obs_dim: int, act_dim: int, batch: int, hidden: tuple[int, ...], device: torch.device, env=None):
    """Stable-Baselines3's SAC with ``net_arch=hidden`` and ``batch_size=batch``: on ``env`` (an SB3
    VecEnv; a Dict observation gets ``MultiInputPolicy``) or, without one, on a dummy Box env of
    ``obs_dim`` with a replay buffer filled with random transitions (for update-only timing with
    ``model.train``)."""
    from stable_baselines3 import SAC  # optional dependency of the benchmarks only
    from stable_baselines3.common.logger import configure

    dict_obs = env is not None and isinstance(env.observation_space, spaces.Dict)
    model = SAC(
        "MultiInputPolicy" if dict_obs else "MlpPolicy",
        env if env is not None else _BoxEnv(obs_dim, act_dim),
        buffer_size=50_000 if env is None else 200_000,
        batch_size=batch,
        learning_starts=0,
        policy_kwargs={"net_arch": list(hidden)},
        device=str(device),
        seed=0,
    )
    model.set_logger(configure(None, []))
    if env is None:
        rng = np.random.default_rng(0)
        rb = model.replay_buffer
        rb.observations[:] = rng.normal(size=rb.observations.shape)
        rb.next_observations[:] = rng.normal(size=rb.next_observations.shape)
        rb.actions[:] = rng.uniform(-1, 1, rb.actions.shape)
        rb.rewards[:] = rng.normal(size=rb.rewards.shape)
        rb.full = True
    return model
