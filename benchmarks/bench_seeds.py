"""Seeds as one batch: updates/s and env steps/s of K seeds trained in one process (agents.seeds,
agents.batched) against K separate processes and against Stable-Baselines3's SAC, at the CARE paper's
MT10 sizes, in one run.

    python benchmarks/bench_seeds.py                         # K = 1, 3, 10; sac-notask-mt10 and care-mt10
    python benchmarks/bench_seeds.py --k 1 3 --rounds 1 --updates 1 --env-steps 20   # a short run

Three parts, each printing its figures:

1. **Networks as one module**: one forward and backward of a 3 x 400 MLP (batch 1,280, the actor's
   sizes) for K seeds, as K separate modules, as ``torch.func.vmap`` of ``functional_call`` over the
   stacked parameters (what :class:`agents.batched.SeedBatch` does), and as hand-written ``baddbmm``
   layers over a leading seed axis.
2. **Updates**: SAC updates of K seeds on filled MT10-shaped replay buffers (batch 128 x 10): the
   batched agent (one update serves K seeds); K separate processes of one seed each, started together,
   each timing its own updates from a common start (their aggregate rate); SB3's SAC in this process
   (one seed; K SB3 processes are at most ``min(K, cores)`` times that, a projection printed as such).
3. **Env steps**: K seeds' MT10 training envs (10 tasks each, random actions) as one ``SeedEnvs`` in this
   process (``--seed-envs sync``) and with a process per seed (``async``), and as K separate processes.

Rates are seed-updates/s (one SAC update of one seed) and env steps/s (one task's env stepped once),
from the fastest of ``--rounds`` interleaved rounds, wall time (CUDA synchronised). The device is
``--device`` (``auto``: CUDA when present); the machine, its CPU features and the load are printed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from bench_updates import HIDDEN, PER_TASK, STATE, TASKS, filled_buffer, mt10_spaces
from harness import Best, Clock, load_average, machine_report, sb3_sac

from agents.batched import SeedBatch
from agents.common.device import resolve_device
from agents.envs import make_train_envs, train_suite
from agents.registry import make_agent
from agents.seeds import SeedEnvs

HERE = Path(__file__).resolve()
ACTION = 4


# -- 1. the networks ----------------------------------------------------------------------------------
def mlp_variants(k: int, device: torch.device) -> dict[str, object]:
    """``{name: fn()}``: each runs one forward and backward of K seeds' 3 x 400 MLPs on their batches."""
    dims = [STATE + TASKS, *HIDDEN, 2 * ACTION]
    gen = torch.Generator().manual_seed(0)
    nets = [
        torch.nn.Sequential(
            *[
                m
                for i, (a, b) in enumerate(zip(dims[:-1], dims[1:]))
                for m in ([torch.nn.ReLU()] if i else []) + [torch.nn.Linear(a, b)]
            ]
        ).to(device)
        for _ in range(k)
    ]
    x = torch.randn(k, TASKS * PER_TASK, dims[0], generator=gen).to(device)
    params, buffers = torch.func.stack_module_state(nets)  # type: ignore[arg-type]
    weights = [
        torch.randn(k, a, b, generator=gen).to(device).requires_grad_() for a, b in zip(dims[:-1], dims[1:])
    ]
    biases = [torch.zeros(k, 1, b, device=device, requires_grad=True) for b in dims[1:]]

    def separate() -> None:
        sum(net(x[i]).sum() for i, net in enumerate(nets)).backward()  # type: ignore[union-attr]

    def vmapped() -> None:
        def one(p, b, xi):
            return torch.func.functional_call(nets[0], (p, b), (xi,))

        torch.func.vmap(one)(params, buffers, x).sum().backward()

    def bmm() -> None:
        h = x
        for i, (w, b) in enumerate(zip(weights, biases)):
            h = torch.baddbmm(b, torch.relu(h) if i else h, w)
        h.sum().backward()

    return {"K modules": separate, "vmap(functional_call)": vmapped, "baddbmm over seeds": bmm}


def networks(args: argparse.Namespace, device: torch.device) -> None:
    print("\n== 1. one forward + backward of K seeds' 3 x 400 MLPs, batch 1280 (ms, best of rounds)")
    clock = Clock(device)
    for k in args.k:
        variants = mlp_variants(k, device)
        best = {name: Best() for name in variants}
        for fn in variants.values():
            fn()  # warm-up
        for _ in range(args.rounds):
            for name, fn in variants.items():
                with clock.time(best[name], per=args.updates):
                    for _ in range(args.updates):
                        fn()
        print(f"K={k:2d}: " + "; ".join(f"{n} {b.wall * 1e3:,.1f}" for n, b in best.items()))


# -- 2. updates ---------------------------------------------------------------------------------------
def batched_updates(preset: str, k: int, device: torch.device, bufs: list, rounds: int, n: int) -> float:
    agents = [make_agent(preset, *mt10_spaces(), device=device, seed=s) for s in range(k)]
    batch = SeedBatch(agents)
    rngs = [np.random.default_rng(s) for s in range(k)]

    def run(m: int) -> None:
        for _ in range(m):
            batch.update([b.sample(r, PER_TASK) for b, r in zip(bufs, rngs)])

    run(1)
    best, clock = Best(), Clock(device)
    for _ in range(rounds):
        with clock.time(best, per=n):
            run(n)
    return k / best.wall


def worker_updates(preset: str, device: str, n: int, start: float, threads: int) -> dict[str, float]:
    """One separate process of one seed (``--worker updates``): warm up, wait for ``start``, time n."""
    torch.set_num_threads(threads)
    dev = resolve_device(device)
    agent = make_agent(preset, *mt10_spaces(), device=dev, seed=0)
    buf, rng = filled_buffer(np.random.default_rng(0), dev, per_task=1000), np.random.default_rng(0)
    agent.update(buf.sample(rng, PER_TASK))
    ready = time.time()
    while time.time() < start:
        time.sleep(0.01)
    for _ in range(n):
        agent.update(buf.sample(rng, PER_TASK))
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    return {"ready": ready, "end": time.time(), "updates": n}


def separate(kind: str, k: int, extra: list[str], n: int, lead_s: float) -> float:
    """K separate worker processes started together; their aggregate rate from the common start."""
    start = time.time() + lead_s
    cmd = [sys.executable, str(HERE), "--worker", kind, "--start", str(start), "--updates", str(n), *extra]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True) for _ in range(k)]
    outs = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]
    if any(o["ready"] > start for o in outs):
        print(f"  (warning: a worker was not ready at the common start; raise --lead-s above {lead_s})")
    return sum(o["updates"] for o in outs) / (max(o["end"] for o in outs) - start)


def sb3_updates(device: torch.device, rounds: int, n: int) -> float:
    model = sb3_sac(STATE + TASKS, ACTION, TASKS * PER_TASK, HIDDEN, device)
    model.train(gradient_steps=1, batch_size=TASKS * PER_TASK)
    best, clock = Best(), Clock(device)
    for _ in range(rounds):
        with clock.time(best, per=n):
            model.train(gradient_steps=n, batch_size=TASKS * PER_TASK)
    return 1 / best.wall


def updates(args: argparse.Namespace, device: torch.device) -> None:
    print(f"\n== 2. seed-updates/s (one SAC update of one seed), batch {TASKS * PER_TASK}, 3 x 400")
    bufs = [filled_buffer(np.random.default_rng(s), device, per_task=1000) for s in range(max(args.k))]
    sb3 = None if args.skip_sb3 else sb3_updates(device, args.rounds, args.updates)
    cores = os.cpu_count() or 1
    for preset in args.presets:
        for k in args.k:
            ours = batched_updates(preset, k, device, bufs[:k], args.rounds, args.updates)
            extra = ["--preset", preset, "--device", str(device), "--threads", str(torch.get_num_threads())]
            apart = separate("updates", k, extra, args.updates, args.lead_s)
            line = f"{preset} K={k:2d}: one process {ours:,.2f}; {k} separate processes {apart:,.2f}"
            line += f" ({ours / apart:.2f}x)"
            if sb3 is not None:
                line += f"; SB3, one process {sb3:,.2f}, {k} processes at most {sb3 * min(k, cores):,.2f}"
                line += " (projected)"
            print(line, flush=True)


# -- 3. env steps -------------------------------------------------------------------------------------
def train_envs(env_id: str, seed: int, vector: str = "sync"):
    suite = train_suite(env_id, None)
    envs = make_train_envs(env_id, suite, suite.default_split, 150, "fixed", vector, {})
    envs.reset(seed=seed)
    return envs


def step_rate(envs: SeedEnvs, k: int, n_envs: int, rounds: int, n: int) -> float:
    rng = np.random.default_rng(0)
    actions = [rng.uniform(-1, 1, (n_envs, ACTION)).astype(np.float32) for _ in range(k)]
    envs.step(actions)
    best, clock = Best(), Clock(torch.device("cpu"))
    for _ in range(rounds):
        with clock.time(best, per=n):
            for _ in range(n):
                envs.step(actions)
    return k * n_envs / best.wall


def worker_envs(env_id: str, n: int, start: float) -> dict[str, float]:
    envs = train_envs(env_id, 0)
    action = np.zeros((envs.num_envs, ACTION), np.float32)
    envs.step(action)
    ready = time.time()
    while time.time() < start:
        time.sleep(0.01)
    for _ in range(n):
        envs.step(action)
    return {"ready": ready, "end": time.time(), "updates": n * envs.num_envs}


def env_steps(args: argparse.Namespace) -> None:
    from agents.env_process import EnvProcess

    print(f"\n== 3. env steps/s of K seeds' {args.env_id} training envs (one step of one task's env)")
    for k in args.k:
        here = SeedEnvs([train_envs(args.env_id, s) for s in range(k)])
        n_envs = here.envs[0].num_envs
        sync = step_rate(here, k, n_envs, args.rounds, args.env_steps)
        here.close()
        suite = train_suite(args.env_id, None)
        procs = [
            EnvProcess(args.env_id, suite, suite.default_split, 150, "fixed", "sync", {}) for _ in range(k)
        ]
        for s, p in enumerate(procs):
            p.reset(seed=s)
        async_ = step_rate(SeedEnvs(procs), k, n_envs, args.rounds, args.env_steps)
        for p in procs:
            p.close()
        apart = separate("envs", k, ["--env-id", args.env_id], args.env_steps, args.lead_s)
        print(
            f"K={k:2d}: one process, sync {sync:,.0f}; async (a process per seed) {async_:,.0f}; "
            f"{k} separate processes {apart:,.0f}",
            flush=True,
        )


# -- what fits in a time budget (scripts/device_mt10.sh) ------------------------------------------------
PAPER_RANDOM, HORIZON, EVAL_EVERY, EVAL_EPISODES = 1_500, 150, 10_000, 5
"""The paper's MT10 run: random steps first, episode length, evaluation period and episodes."""


def seconds_for(steps: int, update_s: float, step_s: float, k: int) -> float:
    """Projected wall time of a K-seed MT10 run of ``steps`` per task: the random steps, then one env
    step and one batched update per vector step, and the periodic evaluations (each seed's in turn, a
    vector step of its 10 tasks per episode step, as slow as a training step of the seeds' envs)."""
    evaluations = steps // EVAL_EVERY + 1
    eval_s = evaluations * k * EVAL_EPISODES * HORIZON * step_s
    return min(steps, PAPER_RANDOM) * step_s + max(0, steps - PAPER_RANDOM) * (step_s + update_s) + eval_s


def fit(args: argparse.Namespace, device: torch.device) -> None:
    """Time ``--updates`` batched updates of K seeds per preset and ``--env-steps`` steps of the K seeds'
    envs (a process per seed), then print the projection of the paper's 100K run and a line ``FIT
    <preset> <steps>``: the largest budget (whole episodes, at most ``--fit-steps``) whose projection
    fits in ``--fit`` seconds when the presets run one after the other with equal shares."""
    from agents.env_process import EnvProcess

    k = args.k[-1]
    share = args.fit / len(args.presets)
    suite = train_suite(args.env_id, None)
    spec = (args.env_id, suite, suite.default_split, HORIZON, "fixed", "sync", {})
    procs = [EnvProcess(*spec) for _ in range(k)]
    for s, p in enumerate(procs):
        p.reset(seed=s)
    n_envs = procs[0].num_envs
    step_s = k * n_envs / step_rate(SeedEnvs(procs), k, n_envs, 1, args.env_steps)
    for p in procs:
        p.close()
    bufs = [filled_buffer(np.random.default_rng(s), device, per_task=1000) for s in range(k)]
    print(f"{k} seeds' envs (a process per seed): {step_s * 1e3:.2f} ms per vector step")
    for preset in args.presets:
        update_s = k / batched_updates(preset, k, device, bufs, 1, args.updates)
        paper = seconds_for(100_000, update_s, step_s, k)
        steps = args.fit_steps
        while steps > HORIZON and seconds_for(steps, update_s, step_s, k) > share:
            steps -= HORIZON
        steps = max(HORIZON, steps - steps % HORIZON)
        print(
            f"{preset}, {k} seeds: {update_s * 1e3:.1f} ms per batched update ({args.updates} timed); "
            f"the paper's 100K run would take {paper / 60:.1f} min; in {share:.0f} s fit {steps:,} steps "
            f"per task ({seconds_for(steps, update_s, step_s, k):.0f} s projected)"
        )
        print(f"FIT {preset} {steps}", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto (CUDA when present)")
    p.add_argument("--k", type=int, nargs="+", default=[1, 3, 10], help="numbers of seeds")
    p.add_argument("--presets", nargs="+", default=["sac-notask-mt10", "care-mt10"])
    p.add_argument("--rounds", type=int, default=3, help="timed rounds (the fastest counts)")
    p.add_argument("--updates", type=int, default=3, help="updates (and MLP passes) per round")
    p.add_argument("--env-steps", type=int, default=50, help="vector env steps per round")
    p.add_argument("--env-id", default="bcmdp/MT10-v0")
    p.add_argument("--threads", type=int, default=1, help="torch threads of this and every worker process")
    p.add_argument("--lead-s", type=float, default=60.0, help="seconds the separate processes get to start")
    p.add_argument("--parts", nargs="+", default=["networks", "updates", "envs"])
    p.add_argument("--skip-sb3", action="store_true")
    p.add_argument("--fit", type=float, help="only say what fits in this many seconds (K = the last --k)")
    p.add_argument("--fit-steps", type=int, default=100_000, help="the budget --fit trims (steps per task)")
    p.add_argument("--worker", choices=("updates", "envs"), help=argparse.SUPPRESS)
    p.add_argument("--start", type=float, help=argparse.SUPPRESS)
    p.add_argument("--preset", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker == "updates":
        print(json.dumps(worker_updates(args.preset, args.device, args.updates, args.start, args.threads)))
        return
    if args.worker == "envs":
        print(json.dumps(worker_envs(args.env_id, args.updates, args.start)))
        return
    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    print("\n".join(machine_report(device)))
    print(f"device {device}; K = {args.k}; best of {args.rounds} rounds; {args.threads} torch thread(s)")
    t0 = time.perf_counter()
    if args.fit is not None:
        fit(args, device)
        return
    if "networks" in args.parts:
        networks(args, device)
    if "updates" in args.parts:
        updates(args, device)
    if "envs" in args.parts:
        env_steps(args)
    print(f"\ntimed in {time.perf_counter() - t0:.0f} s; load average after: {load_average()}")


if __name__ == "__main__":
    main()
