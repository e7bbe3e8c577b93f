"""End-to-end training throughput on MT10 with CARE, what the loop adds beyond updates and env steps,
and Stable-Baselines3's SAC on the same envs with the same update schedule, all measured in one run.

    python benchmarks/bench_train.py                    # MT10, the paper's CARE, 1 thread, bf16 auto
    python benchmarks/bench_train.py --bf16 false --rounds 5 --steps 100

One sub-env per task (10), one update of batch 128 x 10 per vector step after a random phase, episodes
of ``--steps`` steps (shorter than the paper's 150 so that rounds stay short; a reset of the 10 envs
then comes every ``--steps`` steps, which the end-to-end figure includes). In each of ``--rounds``
interleaved rounds, ``--steps`` vector steps of each of:

- **end to end**: the trainer's own loop (``Trainer._episode``: act, step the envs, store, sample,
  update, the per-episode log row);
- **updates only**: ``agent.update(buffer.sample(...))`` on the trainer's agent and buffer;
- **envs only**: the trainer's vector env stepped with random actions (and reset once per episode);
- **SB3 end to end**: ``SAC("MultiInputPolicy").learn(...)`` on a ``DummyVecEnv`` of the 10 tasks
  (observation and one-hot task id, what multi-task SAC sees), ``train_freq=1, gradient_steps=1,
  batch_size=1280``, 3 x 400 layers: one update of batch 1280 per vector step, as ours;
- **SB3 updates only**: ``model.train(gradient_steps=1, batch_size=1280)``.

The fastest round counts, per CPU second at one thread (wall seconds too; see benchmarks/harness.py).
The loop's overhead is end to end minus updates only minus envs only, as a share of end to end. The
projection of the paper's smallest run (MT10, 100,000 steps per task: 1,500 random vector steps, then
98,500 with an update) uses these per-step times; periodic evaluations are not included.
"""

from __future__ import annotations

import argparse
import tempfile
import warnings

import gymnasium as gym
import numpy as np
import torch
from harness import Timed, interleaved, load_average, machine_report, sb3_sac
from stable_baselines3.common.vec_env import DummyVecEnv

import bcmdp
from agents.trainer import TrainConfig, Trainer

PAPER_STEPS, PAPER_RANDOM = 100_000, 1_500
"""The paper's MT10 budget per task and its random-action steps (CARE appendix, table 1)."""

GOALS = {"fp32": 1.25, "bf16": 3.0}
"""Issue 12: the end-to-end ratio to SB3 should reach the update ratio's goal of its precision (CARE)."""


class OneTask(gym.Wrapper):
    """A bcmdp env that always resets into ``task`` (one sub-env per task, as the trainer's vector env)."""

    def __init__(self, env: gym.Env, task: str) -> None:
        super().__init__(env)
        self.task = task

    def reset(self, *, seed=None, options=None):
        return self.env.reset(seed=seed, options={**(options or {}), "task": self.task})


def sb3_on_the_same_envs(trainer: Trainer, steps: int):
    """SB3's SAC on a DummyVecEnv of the trainer's tasks with the trainer's env settings, the state and
    the task id as observation; learning starts after ``steps`` random vector steps."""
    cfg = trainer.cfg
    kwargs = {**trainer.cfg.env_kwargs(), "context": ("task_id",)}
    env_id = bcmdp.resolve_id(cfg.env_id)
    make = [
        lambda t=t: OneTask(gym.make(env_id, max_episode_steps=trainer.horizon, goals=cfg.goals, **kwargs), t)
        for t in trainer.tasks
    ]
    env = DummyVecEnv(make)
    env.seed(cfg.seed)
    n = env.num_envs
    model = sb3_sac(0, 0, trainer.agent_config.batch_per_task * n, (400, 400, 400), trainer.device, env=env)
    model.learning_starts = steps * n
    with warnings.catch_warnings():  # SB3's episode statistics before the first episode ends
        warnings.simplefilter("ignore", RuntimeWarning)
        model.learn(total_timesteps=steps * n + n)  # the random phase and one update
    return model


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env-id", default="bcmdp/MT10-v0")
    p.add_argument("--agent", default="care", help="a preset, or care / sac for the paper's")
    p.add_argument("--steps", type=int, default=40, help="vector steps per episode and per timed round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--bf16", choices=("auto", "true", "false"), default="auto", help="bf16 autocast")
    p.add_argument("--device", default="cpu")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    overrides = [f"init_steps={args.steps}", f"num_threads={args.threads}"]
    if args.bf16 != "auto":
        overrides.append(f"bf16={args.bf16}")
    with tempfile.TemporaryDirectory() as tmp:
        cfg = TrainConfig(
            env_id=args.env_id,
            agent=args.agent,
            steps_per_task=10**9,
            max_episode_steps=args.steps,
            eval_every=0,
            run_dir=f"{tmp}/run",
            interpret=False,
            tensorboard=False,
            progress=False,
            device=args.device,
            agent_overrides=tuple(overrides),
        )
        trainer = Trainer(cfg, quiet=True)
        try:
            return measure(trainer, args)
        finally:
            trainer.close()


def measure(trainer: Trainer, args: argparse.Namespace) -> int:
    agent, buf, envs, device = trainer.agent, trainer.buffer, trainer.envs, trainer.device
    steps, n = args.steps, trainer.n_envs
    print("\n".join(machine_report(device)))
    batch = trainer.agent_config.batch_per_task
    print(
        f"{trainer.cfg.env_id}, {trainer.preset}, {n} sub-envs, batch {batch} x {n}, "
        f"{'bf16 autocast' if agent.bf16 else 'fp32'}, {args.threads} torch thread(s), device {device}; "
        f"episodes of {steps} steps; best of {args.rounds} interleaved rounds of {steps} vector steps"
    )
    trainer._episode()  # the random phase: fills the buffer, no updates
    sb3 = sb3_on_the_same_envs(trainer, steps)
    rng = np.random.default_rng(1)
    low, high = trainer.act_low, trainer.act_high
    cfg = trainer.agent_config

    def end_to_end(k: int) -> None:  # k is always ``steps``: one episode of the trainer's loop
        row = trainer._episode()
        trainer.logger.log("train", trainer.step, row)

    def updates_only(k: int) -> None:
        for _ in range(k):
            agent.update(buf.sample(rng, cfg.batch_per_task))

    def envs_only(k: int) -> None:
        envs.reset()
        for _ in range(k):
            envs.step(rng.uniform(low, high, (n, *low.shape)).astype(np.float32))

    def sb3_end_to_end(k: int) -> None:
        with warnings.catch_warnings():  # SB3's episode statistics before the first episode ends
            warnings.simplefilter("ignore", RuntimeWarning)
            sb3.learn(total_timesteps=k * n, reset_num_timesteps=False)

    def sb3_updates_only(k: int) -> None:
        sb3.train(gradient_steps=k, batch_size=cfg.batch_per_task * n)

    configs = [
        Timed("end to end", end_to_end),
        Timed("updates only", updates_only),
        Timed("envs only", envs_only),
        Timed("SB3 end to end", sb3_end_to_end),
        Timed("SB3 updates only", sb3_updates_only),
    ]
    for c in configs:  # warm-up: one step each, except the loop, whose unit is an episode
        if c.run is not end_to_end:
            c.run(1)
    interleaved(configs, device, args.rounds, steps, warmup=0)
    by_cpu = device.type == "cpu" and args.threads == 1
    report(configs, n, by_cpu, "bf16" if agent.bf16 else "fp32")
    return 0


def report(configs: list[Timed], n_envs: int, by_cpu: bool, dtype: str) -> None:
    t = {c.label: c.best.cpu if by_cpu else c.best.wall for c in configs}
    wall = {c.label: c.best.wall for c in configs}
    clock = "CPU" if by_cpu else "wall"
    print(f"load average after: {load_average()}")
    print(f"{'per vector step':<18}{'ms (' + clock + ')':>11}{'env steps/s':>13}{'ms (wall)':>11}")
    for c in configs:
        print(f"{c.label:<18}{1e3 * t[c.label]:11.1f}{n_envs / t[c.label]:13.1f}{1e3 * wall[c.label]:11.1f}")
    e2e, upd, env = t["end to end"], t["updates only"], t["envs only"]
    overhead = e2e - upd - env
    ratio, upd_ratio = t["SB3 end to end"] / e2e, t["SB3 updates only"] / upd
    sb3_overhead = t["SB3 end to end"] - t["SB3 updates only"] - env
    print(
        f"loop overhead beyond updates and envs: {1e3 * overhead:.1f} ms per vector step, "
        f"{100 * overhead / e2e:.1f}% of end to end (goal: under 10%); SB3's: {1e3 * sb3_overhead:.1f} ms, "
        f"{100 * sb3_overhead / t['SB3 end to end']:.1f}%"
    )
    print(
        f"end to end: {ratio:.2f}x SB3's SAC (updates only: {upd_ratio:.2f}x; goal for {dtype}: "
        f"{GOALS[dtype]}x): {'met' if ratio >= GOALS[dtype] else 'NOT met'}"
    )
    hours = {}
    for kind, times in ((clock, t), ("wall", wall)):
        total = PAPER_RANDOM * times["envs only"] + (PAPER_STEPS - PAPER_RANDOM) * times["end to end"]
        hours[kind] = total / 3600
    shared = f" (the machine to itself); {hours['wall']:.1f} h by wall time, as shared" if by_cpu else ""
    print(
        f"projected paper MT10 100K run ({PAPER_STEPS:,} vector steps, {PAPER_STEPS - PAPER_RANDOM:,} "
        f"updates, no evaluations): {hours[clock]:.1f} h by {clock} time{shared}"
    )


if __name__ == "__main__":
    raise SystemExit(main())
