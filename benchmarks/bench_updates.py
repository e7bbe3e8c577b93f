"""Update throughput of our multi-task SAC and CARE against Stable-Baselines3's SAC, and achieved
against peak matmul FLOP/s, all measured in one run; optionally the learning effect of bf16.

    python benchmarks/bench_updates.py                    # speed, paper sizes (MT10: batch 128 x 10)
    python benchmarks/bench_updates.py --threads 1 2      # thread counts to compare
    python benchmarks/bench_updates.py --learning         # also: toy-suite success, fp32 vs bf16

Sizes are MT10's: 39-d state, 10 tasks, 384-d embedding, 4-d action, batch 1280, 3 x 400 ReLU layers,
k = 6 experts for CARE. SB3 gets the same batch and ``net_arch=[400, 400, 400]`` on a Box observation
of state + one-hot task (what multi-task SAC sees). Every update includes sampling its batch from a
filled replay buffer (``model.train(gradient_steps=N, batch_size=1280)`` for SB3). FLOPs per update
are counted with ``torch.utils.flop_counter.FlopCounterMode`` (matmuls, forward and backward).
"""

from __future__ import annotations

import argparse
import platform
import time

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torch.utils.flop_counter import FlopCounterMode

from agents import make_agent
from agents.common import ReplayBuffer

STATE, TASKS, EMB, ACT, PER_TASK = 39, 10, 384, 4, 128


def mt10_spaces() -> tuple[spaces.Dict, spaces.Box]:
    obs = spaces.Dict(
        {
            "observation": spaces.Box(-np.inf, np.inf, (STATE,), np.float64),
            "task_id": spaces.Discrete(TASKS),
            "embedding": spaces.Box(-1.0, 1.0, (EMB,), np.float32),
        }
    )
    return obs, spaces.Box(-1.0, 1.0, (ACT,), np.float32)


def filled_buffer(rng: np.random.Generator, per_task: int = 5000) -> ReplayBuffer:
    obs_space, act_space = mt10_spaces()
    buf = ReplayBuffer(obs_space, act_space, per_task * TASKS)
    table = rng.normal(size=(TASKS, EMB)).astype(np.float32)
    for t in range(TASKS):
        o = {"observation": rng.normal(size=(per_task, STATE)), "task_id": np.full(per_task, t)}
        o["embedding"] = np.repeat(table[t : t + 1], per_task, 0)
        buf.add(o, rng.uniform(-1, 1, (per_task, ACT)), rng.normal(size=per_task), o, np.zeros(per_task))
    return buf


def peak_matmul(dtype: torch.dtype, n: int = 2048, reps: int = 10) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    for _ in range(3):
        a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - t)


def bench_ours(name: str, bf16: bool, buf: ReplayBuffer, updates: int) -> tuple[float, float]:
    obs_space, act_space = mt10_spaces()
    agent = make_agent(name, obs_space, act_space, device="cpu", seed=0, bf16=bf16)
    rng = np.random.default_rng(0)
    with FlopCounterMode(display=False) as counter:
        agent.update(buf.sample(rng, PER_TASK))
    flops = counter.get_total_flops()
    for _ in range(3):
        agent.update(buf.sample(rng, PER_TASK))
    t = time.perf_counter()
    for _ in range(updates):
        agent.update(buf.sample(rng, PER_TASK))
    return updates / (time.perf_counter() - t), flops


class _BoxEnv(gym.Env):
    """State + one-hot task as a flat Box (what SB3's MlpPolicy needs); never stepped."""

    observation_space = spaces.Box(-np.inf, np.inf, (STATE + TASKS,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (ACT,), np.float32)

    def reset(self, *, seed=None, options=None):
        return np.zeros(STATE + TASKS, np.float32), {}

    def step(self, action):
        return np.zeros(STATE + TASKS, np.float32), 0.0, False, False, {}


def bench_sb3(updates: int) -> tuple[float, float]:
    from stable_baselines3 import SAC
    from stable_baselines3.common.logger import configure

    n = 50_000
    model = SAC(
        "MlpPolicy",
        _BoxEnv(),
        buffer_size=n,
        batch_size=TASKS * PER_TASK,
        learning_starts=0,
        policy_kwargs={"net_arch": [400, 400, 400]},
        device="cpu",
        seed=0,
    )
    model.set_logger(configure(None, []))
    rng = np.random.default_rng(0)
    rb = model.replay_buffer
    rb.observations[:] = rng.normal(size=rb.observations.shape)
    rb.next_observations[:] = rng.normal(size=rb.next_observations.shape)
    rb.actions[:] = rng.uniform(-1, 1, rb.actions.shape)
    rb.rewards[:] = rng.normal(size=rb.rewards.shape)
    rb.full = True
    with FlopCounterMode(display=False) as counter:
        model.train(gradient_steps=1, batch_size=TASKS * PER_TASK)
    flops = counter.get_total_flops()
    model.train(gradient_steps=3, batch_size=TASKS * PER_TASK)
    t = time.perf_counter()
    model.train(gradient_steps=updates, batch_size=TASKS * PER_TASK)
    return updates / (time.perf_counter() - t), flops


def speed(threads: list[int], updates: int, skip_sb3: bool) -> None:
    rng = np.random.default_rng(0)
    buf = filled_buffer(rng)
    print(
        f"torch {torch.__version__}, {platform.processor() or platform.machine()}, mkldnn bf16 "
        f"{torch.backends.mkldnn.is_available()}; batch {TASKS * PER_TASK}, {updates} timed updates each"
    )
    for th in threads:
        torch.set_num_threads(th)
        peak32, peak16 = peak_matmul(torch.float32), peak_matmul(torch.bfloat16)
        print(f"\n== {th} thread(s): peak matmul fp32 {peak32 / 1e9:,.0f}, bf16 {peak16 / 1e9:,.0f} GFLOP/s")
        rows = []
        if not skip_sb3:
            rows.append(("SB3 SAC (fp32)", *bench_sb3(updates), peak32))
        for name, label in (("sac-mt10", "multi-task SAC"), ("care-mt10", "CARE (k=6)")):
            for bf16 in (False, True):
                ups, fl = bench_ours(name, bf16, buf, updates)
                rows.append((f"{label} ({'bf16' if bf16 else 'fp32'})", ups, fl, peak16 if bf16 else peak32))
        base = rows[0][1] if not skip_sb3 else None
        print(
            f"{'agent':<24}{'updates/s':>10}{'ms/upd':>8}{'GFLOP/upd':>11}{'GFLOP/s':>9}"
            f"{'% peak':>8}{'x SB3':>7}"
        )
        for label, ups, fl, peak in rows:
            ratio = f"{ups / base:7.2f}" if base else "      -"
            print(
                f"{label:<24}{ups:10.2f}{1e3 / ups:8.1f}{fl / 1e9:11.2f}{fl * ups / 1e9:9.0f}"
                f"{100 * fl * ups / peak:7.0f}%{ratio}"
            )


def learning(seeds: list[int], steps: int) -> None:
    """Toy-suite success of CARE after the same number of vector steps, fp32 vs bf16, same seeds."""
    from agents.common.quicktrain import evaluate_success, train

    print(f"\n== learning effect of bf16: care-toy on bcmdp/Toy-v0, {steps} vector steps, seeds {seeds}")
    for bf16 in (False, True):
        succ = []
        t = time.perf_counter()
        for s in seeds:
            agent = train("care-toy", "bcmdp/Toy-v0", steps, seed=s, bf16=bf16)
            succ.append(evaluate_success(agent, "bcmdp/Toy-v0", episodes=10, seed=1000 + s))
        m, se = np.mean(succ), np.std(succ, ddof=1) / np.sqrt(len(succ)) if len(succ) > 1 else 0.0
        print(
            f"{'bf16' if bf16 else 'fp32'}: success {m:.3f} +- {se:.3f} "
            f"(per seed {np.round(succ, 3).tolist()}), "
            f"{time.perf_counter() - t:.0f} s"
        )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--updates", type=int, default=20, help="timed updates per configuration")
    p.add_argument("--skip-sb3", action="store_true")
    p.add_argument("--learning", action="store_true", help="also compare fp32 and bf16 learning on the toy")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=3000, help="vector steps per learning run")
    a = p.parse_args()
    speed(a.threads, a.updates, a.skip_sb3)
    if a.learning:
        torch.set_num_threads(1)
        learning(a.seeds, a.steps)


if __name__ == "__main__":
    main()
