"""Update throughput of every method of the registry at MT10's sizes, against plain multi-task SAC and
Stable-Baselines3's SAC, and achieved against the peak matmul rate, all measured in one run; optionally
the learning effect of bf16.

    python benchmarks/bench_updates.py                    # every method at the paper's MT10 sizes, 1 thread
    python benchmarks/bench_updates.py --methods sac care pcgrad --threads 1 2
    python benchmarks/bench_updates.py --bf16             # bf16 rows even where bf16 is slow (minutes)
    python benchmarks/bench_updates.py --device cuda --compile-mode reduce-overhead   # a GPU, CUDA graphs
    python benchmarks/bench_updates.py --learning         # also: toy-suite learning, fp32 vs bf16

Sizes are MT10's: 39-d state, 10 tasks, 384-d embedding, 4-d action, batch 1280; each method runs its
``-mt10`` preset (the paper's settings: 3 x 400 ReLU layers, PCGrad's 5 x 400, CARE's k = 6, ...). SB3
gets the same batch and ``net_arch=[400, 400, 400]`` on a Box observation of state + one-hot task (what
multi-task SAC sees). Every update includes sampling its batch from a filled replay buffer
(``model.train(gradient_steps=N, batch_size=1280)`` for SB3). FLOPs per update are counted with
``torch.utils.flop_counter.FlopCounterMode`` (matmuls, forward and backward), and the dtype column says
in which dtypes those matmuls actually ran (as dispatched, after autocast). ``x sac`` is each row's rate
over plain multi-task SAC's in the same dtype; ``x SB3`` over SB3's fp32 rate. ``mm %`` and ``mm ms`` are
the ceiling: the update's matmuls replayed on their own (``MatmulCensus.replay``), and each goal line says
how much of an update the goal leaves to everything beside them.

bf16 rows run where ``agents.common.device.fast_bf16`` finds fast bf16 matmuls (AMX tiles, a bf16 GPU)
or with ``--bf16``; on a CPU without them a bf16 matmul runs at a fraction of fp32's rate (the bf16
peak probe alone takes minutes here). Timing: benchmarks/harness.py (interleaved rounds, fastest
counts; CPU time and wall time). The goals of issue 12 are printed as ratios at the end.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings

import numpy as np
import torch
from gymnasium import spaces
from harness import MatmulCensus, Timed, interleaved, load_average, machine_report, peak_matmul, sb3_sac
from torch.utils.flop_counter import FlopCounterMode

from agents import make_agent
from agents.common import ReplayBuffer
from agents.common.device import fast_bf16, resolve_device
from agents.policy import AgentPolicy
from agents.registry import PRESETS
from agents.trainer import TrainConfig, Trainer
from bcmdp.evaluation import evaluate

STATE, TASKS, EMB, ACT, PER_TASK, HIDDEN = 39, 10, 384, 4, 128, (400, 400, 400)

METHODS = [name.removesuffix("-toy") for name in PRESETS if name.endswith("-toy")]
"""Every method family of the registry (each has a toy and an MT10 preset); ``sac`` is timed first."""

GOALS = {
    ("sac-mt10", "fp32"): (1.4, 0.85),
    ("care-mt10", "fp32"): (1.25, 0.85),
    ("care-mt10", "bf16"): (3.0, 0.40),
}
"""Issue 12's goals: (preset, dtype) -> (at least this many times SB3's fp32 update rate, at least this
share of the peak matmul rate of that dtype)."""


def mt10_spaces() -> tuple[spaces.Dict, spaces.Box]:
    obs = spaces.Dict(
        {
            "observation": spaces.Box(-np.inf, np.inf, (STATE,), np.float64),
            "task_id": spaces.Discrete(TASKS),
            "embedding": spaces.Box(-1.0, 1.0, (EMB,), np.float32),
        }
    )
    return obs, spaces.Box(-1.0, 1.0, (ACT,), np.float32)


def filled_buffer(rng: np.random.Generator, device: torch.device, per_task: int = 5000) -> ReplayBuffer:
    obs_space, act_space = mt10_spaces()
    buf = ReplayBuffer(obs_space, act_space, per_task * TASKS, device=device)
    table = rng.normal(size=(TASKS, EMB)).astype(np.float32)
    for t in range(TASKS):
        o = {"observation": rng.normal(size=(per_task, STATE)), "task_id": np.full(per_task, t)}
        o["embedding"] = np.repeat(table[t : t + 1], per_task, 0)
        buf.add(o, rng.uniform(-1, 1, (per_task, ACT)), rng.normal(size=per_task), o, np.zeros(per_task))
    return buf


def counted(config: Timed, device: torch.device, counting: Timed | None = None) -> Timed:
    """``config`` with the matmul FLOPs of one unit, the dtypes they ran in and the time they take on
    their own filled in, counted on ``counting`` (an eager twin of a compiled configuration: the same
    maths) or on itself."""
    census = MatmulCensus()
    with FlopCounterMode(display=False) as counter, census:
        (counting or config).run(1)
    config.flops, config.note = counter.get_total_flops(), census.summary()
    config.matmuls_alone = census.replay(device)
    return config


def ours(
    label: str,
    preset: str,
    bf16: bool,
    buf: ReplayBuffer,
    device: torch.device,
    compile_mode: str | None = None,
) -> Timed:
    """One of our agents: ``run(n)`` does n updates, each sampling its own batch. With ``compile_mode``
    the first update (compiling) is timed and reported in the label."""

    def timed(mode: str | None) -> Timed:
        agent = make_agent(preset, *mt10_spaces(), device=device, seed=0, bf16=bf16, compile_mode=mode)
        rng = np.random.default_rng(0)

        def run(n: int) -> None:
            for _ in range(n):
                agent.update(buf.sample(rng, PER_TASK))

        dtype = "bf16" if bf16 else "fp32"
        name = f"{label} ({dtype}{', ' + mode if mode else ''})"
        return Timed(name, run, dtype=dtype, key=preset, compile_mode=mode)

    config = timed(compile_mode)
    if compile_mode is None:
        return counted(config, device)
    t0 = time.perf_counter()
    config.run(1)
    config.label += f" [compiled in {time.perf_counter() - t0:.0f} s]"
    return counted(config, device, counting=timed(None))


def sb3(device: torch.device) -> Timed:
    model = sb3_sac(STATE + TASKS, ACT, TASKS * PER_TASK, HIDDEN, device)

    def run(n: int) -> None:
        model.train(gradient_steps=n, batch_size=TASKS * PER_TASK)

    return counted(Timed("SB3 SAC (fp32)", run), device)


def speed(args: argparse.Namespace) -> None:
    device = resolve_device(args.device)
    cuda = device.type == "cuda"
    bf16 = fast_bf16(device) if args.bf16 is None else args.bf16
    buf = filled_buffer(np.random.default_rng(0), device)
    if args.compile_mode:
        # Bound to names of their own: ``import torch._dynamo.config`` here would make ``torch`` a local
        # of this function, unbound on the paths without ``--compile-mode``.
        from torch._dynamo import config as dynamo_config
        from torch._inductor import config as inductor_config

        # The agents share their networks' code objects, so without a higher per-frame recompile limit
        # (8) dynamo would run the later configurations partly eagerly; and with the on-disk caches off
        # the compile time printed is that of a first run.
        dynamo_config.recompile_limit = 64
        inductor_config.force_disable_caches = True
        warnings.filterwarnings("ignore", "dynamo_pgo force disabled")  # what the line above asked for
    print("\n".join(machine_report(device)))
    print(
        f"batch {TASKS * PER_TASK}, layers {HIDDEN}; best of {args.rounds} interleaved rounds of "
        f"{args.updates} updates; {'wall time (CUDA synchronised)' if cuda else 'CPU time and wall time'}"
    )
    for threads in args.threads:
        torch.set_num_threads(threads)
        by_cpu = not cuda and threads == 1  # CPU time is a rate only for one thread on the CPU
        peaks = {"fp32": peak_matmul(torch.float32, device)}
        if bf16:
            peaks["bf16"] = peak_matmul(torch.bfloat16, device)
        peak_text = ", ".join(f"{k} {w / 1e9:,.0f} (CPU time {c / 1e9:,.0f})" for k, (w, c) in peaks.items())
        print(f"\n== {threads} thread(s); peak matmul GFLOP/s, wall: {peak_text}")
        configs = [] if args.skip_sb3 else [sb3(device)]
        for family in ["sac", *(m for m in args.methods if m != "sac")]:
            label, preset = family, f"{family}-mt10"
            for use_bf16 in (False, True) if bf16 else (False,):
                configs.append(ours(label, preset, use_bf16, buf, device))
                if args.compile_mode:
                    configs.append(ours(label, preset, use_bf16, buf, device, args.compile_mode))
        t0 = time.perf_counter()
        interleaved(configs, device, args.rounds, args.updates)
        print(f"timed in {time.perf_counter() - t0:.0f} s; load average after: {load_average()}")
        report(configs, peaks, by_cpu, skip_sb3=args.skip_sb3)


def report(configs: list[Timed], peaks: dict[str, tuple[float, float]], by_cpu: bool, skip_sb3: bool) -> None:
    """The table (per configuration: matmul dtypes, rates, FLOPs, share of peak, ratio to SB3) and the
    goals. With ``by_cpu`` the rates are per CPU second (one thread), else per wall second."""
    kind = 1 if by_cpu else 0
    base = None if skip_sb3 else configs[0]
    plain = {c.dtype: c for c in configs if c.key == "sac-mt10" and c.compile_mode is None}
    width = max(24, *(len(c.label) + 2 for c in configs))

    def rate(c: Timed) -> float:
        return 1.0 / (c.best.cpu if by_cpu else c.best.wall)

    print(
        f"{'configuration':<{width}}{'matmul dtypes':<18}{'upd/s':>7}{'wall':>7}{'ms/upd':>8}{'GFLOP':>7}"
        f"{'GFLOP/s':>9}{'% peak':>8}{'mm %':>6}{'mm ms':>7}{'x sac':>7}{'x SB3':>7}{'(wall)':>7}"
    )
    lines = []
    for c in configs:
        share = c.flops * rate(c) / peaks[c.dtype][kind]
        alone = (c.matmuls_alone.cpu if by_cpu else c.matmuls_alone.wall) if c.matmuls_alone else float("nan")
        ceiling = c.flops / alone / peaks[c.dtype][kind]  # the share of peak if nothing but matmuls took time
        x = rate(c) * (base.best.cpu if by_cpu else base.best.wall) if base else float("nan")
        x_wall = base.best.wall / c.best.wall if base else float("nan")
        sac = plain.get(c.dtype)
        x_sac = rate(c) / rate(sac) if sac else float("nan")
        print(
            f"{c.label:<{width}}{c.note:<18}{rate(c):7.2f}{1 / c.best.wall:7.2f}{1e3 / rate(c):8.1f}"
            f"{c.flops / 1e9:7.2f}{c.flops * rate(c) / 1e9:9.0f}{100 * share:7.0f}%{100 * ceiling:5.0f}%"
            f"{1e3 * alone:7.1f}{x_sac:7.2f}{x:7.2f}{x_wall:7.2f}"
        )
        goal = GOALS.get((c.key, c.dtype))
        if goal and base:
            ok = x >= goal[0] and share >= goal[1]
            lines.append(
                f"  {c.label}: {x:.2f}x SB3 (goal {goal[0]}x), {100 * share:.0f}% of the {c.dtype} peak "
                f"(goal {100 * goal[1]:.0f}%): {'met' if ok else 'NOT met'}. "
                + ceiling_text(goal, ceiling, x, alone * rate(c))
            )
    clock = "CPU" if by_cpu else "wall"
    print(
        f"(upd/s, % peak, x sac and x SB3 per {clock} second; 'wall' and '(wall)' per wall second; "
        "'mm %' and 'mm ms': the update's matmuls replayed on their own, each at its best (hot in cache), "
        "their share of peak and their time)"
    )
    if lines:
        print("goals (issue 12):\n" + "\n".join(lines))


def ceiling_text(goal: tuple[float, float], ceiling: float, x: float, matmul_share: float) -> str:
    """What the goal asks of everything in an update but its matmuls, given that the matmuls alone (each
    at its best) run at ``ceiling`` of the peak and take ``matmul_share`` of the update now, at ``x``
    times SB3."""
    best_x = x / matmul_share  # the ratio to SB3 if nothing but the matmuls took time
    room = 1 - goal[1] / ceiling  # the share of the update the goal's share of peak leaves to the rest
    text = (
        f"Its matmuls alone run at {100 * ceiling:.0f}% of the peak and take {100 * matmul_share:.0f}% "
        f"of the update; with nothing else it would run at {best_x:.2f}x SB3. "
    )
    if room <= 0 or best_x < goal[0]:
        return text + "The goal is out of reach without faster matmuls or fewer FLOPs."
    left = min(room, 1 - goal[0] / best_x)
    now = 1 - matmul_share
    return (
        text + f"The goal leaves {100 * left:.0f}% of the update to everything else (now {100 * now:.0f}%)."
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
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    p.add_argument("--threads", type=int, nargs="+", default=[1])
    p.add_argument("--methods", nargs="+", default=METHODS, choices=METHODS, help="method families to time")
    p.add_argument("--updates", type=int, default=3, help="updates per timed round")
    p.add_argument("--rounds", type=int, default=5, help="interleaved timed rounds per configuration")
    p.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=None,
                   help="bf16 rows on or off (default: where bf16 matmuls are fast)")  # fmt: skip
    p.add_argument("--compile-mode", choices=("default", "reduce-overhead", "max-autotune"),
                   help="also time our agents compiled so (reduce-overhead: CUDA graphs)")  # fmt: skip
    p.add_argument("--skip-sb3", action="store_true")
    p.add_argument("--learning", action="store_true", help="also compare fp32 and bf16 learning on the toy")
    p.add_argument("--no-speed", action="store_true", help="skip the speed part")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=3000, help="vector steps per learning run")
    a = p.parse_args()
    if not a.no_speed:
        speed(a)
    if a.learning:
        torch.set_num_threads(1)
        learning(a.seeds, a.steps)


if __name__ == "__main__":
    main()
