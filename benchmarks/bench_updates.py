"""Update throughput of our multi-task SAC and CARE against Stable-Baselines3's SAC, and achieved
against peak matmul FLOP/s, all measured in one run; optionally the learning effect of bf16.

    python benchmarks/bench_updates.py                    # speed, paper sizes (MT10: batch 128 x 10)
    python benchmarks/bench_updates.py --threads 1 2      # thread counts to compare
    python benchmarks/bench_updates.py --learning         # also: toy-suite learning, fp32 vs bf16

Sizes are MT10's: 39-d state, 10 tasks, 384-d embedding, 4-d action, batch 1280, 3 x 400 ReLU layers,
k = 6 experts for CARE. SB3 gets the same batch and ``net_arch=[400, 400, 400]`` on a Box observation
of state + one-hot task (what multi-task SAC sees). Every update includes sampling its batch from a
filled replay buffer (``model.train(gradient_steps=N, batch_size=1280)`` for SB3). FLOPs per update
are counted with ``torch.utils.flop_counter.FlopCounterMode`` (matmuls, forward and backward).
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torch.utils.flop_counter import FlopCounterMode

from agents import make_agent
from agents.common import ReplayBuffer
from agents.policy import AgentPolicy
from agents.trainer import TrainConfig, Trainer
from bcmdp.evaluation import evaluate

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


class _Ours:
    """One of our agents, ready to time: ``run(n)`` does n updates, each sampling its own batch."""

    def __init__(self, name: str, bf16: bool, buf: ReplayBuffer, fp32_encoder: bool = False) -> None:
        obs_space, act_space = mt10_spaces()
        self.agent = make_agent(name, obs_space, act_space, device="cpu", seed=0, bf16=bf16)
        if fp32_encoder:  # keep CARE's small encoder layers out of autocast
            self.agent.encoder.autocast = self.agent.encoder_target.autocast = False
        self.buf, self.rng = buf, np.random.default_rng(0)
        with FlopCounterMode(display=False) as counter:
            self.run(1)
        self.flops = counter.get_total_flops()

    def run(self, n: int) -> None:
        for _ in range(n):
            self.agent.update(self.buf.sample(self.rng, PER_TASK))


class _BoxEnv(gym.Env):
    """State + one-hot task as a flat Box (what SB3's MlpPolicy needs); never stepped."""

    observation_space = spaces.Box(-np.inf, np.inf, (STATE + TASKS,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (ACT,), np.float32)

    def reset(self, *, seed=None, options=None):
        return np.zeros(STATE + TASKS, np.float32), {}

    def step(self, action):
        return np.zeros(STATE + TASKS, np.float32), 0.0, False, False, {}


class _SB3:
    """Stable-Baselines3's SAC with the same batch and layers; ``run(n)`` is ``model.train(n, 1280)``."""

    def __init__(self) -> None:
        from stable_baselines3 import SAC
        from stable_baselines3.common.logger import configure

        self.model = SAC(
            "MlpPolicy",
            _BoxEnv(),
            buffer_size=50_000,
            batch_size=TASKS * PER_TASK,
            learning_starts=0,
            policy_kwargs={"net_arch": [400, 400, 400]},
            device="cpu",
            seed=0,
        )
        self.model.set_logger(configure(None, []))
        rng = np.random.default_rng(0)
        rb = self.model.replay_buffer
        rb.observations[:] = rng.normal(size=rb.observations.shape)
        rb.next_observations[:] = rng.normal(size=rb.next_observations.shape)
        rb.actions[:] = rng.uniform(-1, 1, rb.actions.shape)
        rb.rewards[:] = rng.normal(size=rb.rewards.shape)
        rb.full = True
        with FlopCounterMode(display=False) as counter:
            self.run(1)
        self.flops = counter.get_total_flops()

    def run(self, n: int) -> None:
        self.model.train(gradient_steps=n, batch_size=TASKS * PER_TASK)


def speed(threads: list[int], updates: int, rounds: int, skip_sb3: bool) -> None:
    """Every configuration is timed in ``rounds`` interleaved rounds of ``updates`` updates; the
    fastest round counts (robust to other jobs on a shared machine)."""
    rng = np.random.default_rng(0)
    buf = filled_buffer(rng)
    print(
        f"torch {torch.__version__}, {platform.machine()}, mkldnn {torch.backends.mkldnn.is_available()}; "
        f"batch {TASKS * PER_TASK}; best of {rounds} interleaved rounds of {updates} updates"
    )
    for th in threads:
        torch.set_num_threads(th)
        peak32, peak16 = peak_matmul(torch.float32), peak_matmul(torch.bfloat16)
        print(f"\n== {th} thread(s): peak matmul fp32 {peak32 / 1e9:,.0f}, bf16 {peak16 / 1e9:,.0f} GFLOP/s")
        runs: dict[str, tuple[object, float]] = {}
        if not skip_sb3:
            runs["SB3 SAC (fp32)"] = (_SB3(), peak32)
        for name, label in (("sac-mt10", "multi-task SAC"), ("care-mt10", "CARE (k=6)")):
            for bf16 in (False, True):
                runs[f"{label} ({'bf16' if bf16 else 'fp32'})"] = (
                    _Ours(name, bf16, buf),
                    peak16 if bf16 else peak32,
                )
        runs["CARE (bf16, fp32 enc.)"] = (_Ours("care-mt10", True, buf, fp32_encoder=True), peak16)
        best = {k: float("inf") for k in runs}
        for r in range(rounds + 1):
            for k, (bench, _) in runs.items():
                t = time.perf_counter()
                bench.run(updates if r else 2)  # round 0 warms up
                if r:
                    best[k] = min(best[k], (time.perf_counter() - t) / updates)
        base = 1 / best["SB3 SAC (fp32)"] if not skip_sb3 else None
        print(
            f"{'agent':<24}{'updates/s':>10}{'ms/upd':>8}{'GFLOP/upd':>11}{'GFLOP/s':>9}"
            f"{'% peak':>8}{'x SB3':>7}"
        )
        for k, (bench, peak) in runs.items():
            ups, fl = 1 / best[k], bench.flops
            ratio = f"{ups / base:7.2f}" if base else "      -"
            achieved = fl * ups
            print(
                f"{k:<24}{ups:10.2f}{1e3 / ups:8.1f}{fl / 1e9:11.2f}{achieved / 1e9:9.0f}"
                f"{100 * achieved / peak:7.0f}%{ratio}"
            )


def _stderr(x: np.ndarray) -> float:
    return float(x.std(ddof=1) / np.sqrt(x.size)) if x.size > 1 else 0.0


def learning(seeds: list[int], steps: int) -> None:
    """Toy-suite return and success of CARE after the same number of vector steps through the trainer,
    fp32 vs bf16, with the same seeds (and uniform random actions for reference)."""

    def score(policy, seed: int) -> tuple[float, float]:
        rec = evaluate(policy, "bcmdp/Toy-v0", episodes_per_task=10, seed=seed, goals="resample")
        return float(rec["overall"]["mean_return"]), rec.success

    print(f"\n== learning effect of bf16: care-toy on bcmdp/Toy-v0, {steps} vector steps, seeds {seeds}")
    ret, succ = score("random", 1000)
    print(f"random actions: return {ret:.1f}, success {succ:.3f}")
    root = tempfile.mkdtemp(prefix="bench-updates-")
    for bf16 in (False, True):
        res = []
        t = time.perf_counter()
        for s in seeds:
            cfg = TrainConfig(
                env_id="bcmdp/Toy-v0",
                agent="care-toy",
                steps_per_task=steps,
                seed=s,
                goals="resample",
                eval_every=0,
                eval_episodes=1,
                run_dir=f"{root}/{'bf16' if bf16 else 'fp32'}-{s}",
                interpret=False,
                tensorboard=False,
                progress=False,
                agent_overrides=(f"bf16={str(bf16).lower()}", "num_threads=1"),
            )
            trainer = Trainer(cfg, quiet=True)
            trainer.run()
            trainer.close()
            res.append(score(AgentPolicy(trainer.agent), 1000 + s))
        ret, succ = np.array([r[0] for r in res]), np.array([r[1] for r in res])
        print(
            f"{'bf16' if bf16 else 'fp32'}: return {ret.mean():.1f} +- {_stderr(ret):.1f}, "
            f"success {succ.mean():.3f} +- {_stderr(succ):.3f} (per seed {np.round(succ, 3).tolist()}), "
            f"{time.perf_counter() - t:.0f} s"
        )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--updates", type=int, default=5, help="updates per timed round")
    p.add_argument("--rounds", type=int, default=4, help="interleaved timed rounds per configuration")
    p.add_argument("--skip-sb3", action="store_true")
    p.add_argument("--learning", action="store_true", help="also compare fp32 and bf16 learning on the toy")
    p.add_argument("--no-speed", action="store_true", help="skip the speed part")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=3000, help="vector steps per learning run")
    a = p.parse_args()
    if not a.no_speed:
        speed(a.threads, a.updates, a.rounds, a.skip_sb3)
    if a.learning:
        torch.set_num_threads(1)
        learning(a.seeds, a.steps)


if __name__ == "__main__":
    main()
