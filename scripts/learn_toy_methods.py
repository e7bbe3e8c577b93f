"""Every method of the registry on the toy family: trained by the one trainer with its toy preset, several
seeds, on ``bcmdp/Toy-v0`` (12 tasks) and on ``bcmdp/Toy-ZS-v0`` (9 train tasks, 3 held out), then one
table of final and best success (mean +- standard error over seeds) with Welch's t-test against CARE.

    python scripts/learn_toy_methods.py --workers 2                      # everything (about an hour)
    python scripts/learn_toy_methods.py --methods care pcgrad --seeds 0 1 2 --envs Toy-v0
    python scripts/learn_toy_methods.py --table-only --results runs/toy-methods/results.json

"final": each seed's last evaluation; "best": the maximum over evaluation points of the mean over seeds
(the CARE paper's reported figure), with its standard error at that point. ``p``: Welch's two-sided test
of each method's final success against CARE's (``bcmdp.evaluation.stats.welch_ttest``; * below 0.05).
Evaluations are bcmdp's ``care`` protocol (fixed goal per task and seed, ``--eval-episodes`` per task).
Toy-v0 trains on the fixed goals (the paper's setting); Toy-ZS trains on a fresh layout every episode
(``goals=resample``: a policy that memorised one layout per task could not transfer) and is evaluated on
its train tasks and on the held-out tasks. Each run's records are written to ``--results`` as soon as it
ends; a second call with the same file skips the runs it holds (resumable after an interruption).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import torch

from agents.registry import PRESETS
from agents.trainer import TrainConfig, Trainer
from bcmdp.evaluation import training_record
from bcmdp.evaluation.report import compare, plot_learning_curves
from bcmdp.evaluation.stats import final_and_best, welch_ttest
from bcmdp.io import atomic_write

ORDER = (
    "sac",
    "sac-notask",
    "sac-te",
    "mh-sac",
    "pcgrad",
    "soft-mod",
    "film",
    "care",
    "sac-me",
    "sac-metadata",
)
ORDER += ("care-manual", "care-mh", "sac-single")
"""The rows in the order of the CARE paper's tables (baselines, CARE, its ablations, the upper bound)."""
_TOY = [name.removesuffix("-toy") for name in PRESETS if name.endswith("-toy")]
FAMILIES = [f for f in ORDER if f in _TOY] + sorted(set(_TOY) - set(ORDER))
ENVS = {
    # env: (goals in training, splits evaluated, default steps per task)
    "Toy-v0": ("fixed", ("all",), 300),
    "Toy-ZS-v0": ("resample", ("train", "test"), 600),
}
BASELINE = "care"


def run_one(env: str, family: str, seed: int, steps: int, eval_every: int, episodes: int, root: Path) -> dict:
    """One quiet training run; returns ``{split: training record}`` and the wall time."""
    goals, splits, _ = ENVS[env]
    cfg = TrainConfig(
        env_id=f"bcmdp/{env}",
        agent=family,
        steps_per_task=steps,
        seed=seed,
        goals=goals,
        eval_every=eval_every,
        eval_episodes=episodes,
        run_dir=str(root / f"{env}-{family}-s{seed}"),
        interpret=False,
        tensorboard=False,
        progress=False,
        agent_overrides=("num_threads=1",),
    )
    t0 = time.perf_counter()
    trainer = Trainer(cfg, quiet=True, overwrite=True)
    try:
        trainer.run()
    finally:
        trainer.close()
    records = {split: dict(training_record(trainer.evaluations[split])) for split in splits}
    return {"records": records, "wall_s": time.perf_counter() - t0, "preset": trainer.preset}


def _fmt(mean: float, se: float) -> str:
    return f"{mean:.2f} +- {se:.2f}" if se == se else f"{mean:.2f}"


def table(results: dict, families: list[str], envs: list[str]) -> str:
    """The results as one markdown table per (env, split)."""
    out = []
    for env in envs:
        for split in ENVS[env][1]:
            rows = {}
            for family in families:
                runs = [
                    r["records"][split]
                    for k, r in sorted(results.items())
                    if k.split("|")[:2] == [env, family]
                ]
                if runs:
                    rows[family] = (final_and_best(runs), runs)
            if not rows:
                continue
            label = {"all": "all 12 tasks", "train": "9 train tasks", "test": "3 held-out tasks"}[split]
            steps = max(r["time_series"]["steps_per_task"][-1] for _, rs in rows.values() for r in rs)
            out.append(f"\n### {env}, {label} ({steps:,} steps per task)\n")
            out.append("| method | seeds | final success | best mean (step) | p vs care (final) |")
            out.append("|---|---|---|---|---|")
            base = rows.get(BASELINE)
            for family, (fb, _) in rows.items():
                final, best = fb["final"], fb["best"]
                p = ""
                if base is not None and family != BASELINE and len(final["values"]) > 1:
                    test = welch_ttest(final["values"], base[0]["final"]["values"])
                    p = f"{test.pvalue:.3f}{' *' if test.significant() else ''}"
                best_s = f"{_fmt(best['mean'], best['stderr'])} ({best['steps_per_task']:,})" if best else "-"
                final_s = _fmt(final["mean"], final["stderr"])
                out.append(f"| {family} | {final['n_seeds']} | {final_s} | {best_s} | {p} |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--methods", nargs="+", default=FAMILIES, help=f"preset families (default: {FAMILIES})")
    p.add_argument("--envs", nargs="+", default=list(ENVS), choices=list(ENVS))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps-per-task", type=int, nargs="+", default=None, help="one value per env")
    p.add_argument("--evals", type=int, default=4, help="evaluations after step 0 per run")
    p.add_argument("--eval-episodes", type=int, default=5)
    p.add_argument("--run-root", default="runs/toy-methods", help="the run folders go here")
    p.add_argument(
        "--results", default=None, help="the JSON of every run's records (default: RUN_ROOT/results.json)"
    )
    p.add_argument(
        "--table-only", action="store_true", help="print the table of the results file, train nothing"
    )
    p.add_argument("--workers", type=int, default=1, help="runs in parallel (processes of one torch thread)")
    p.add_argument("--plots", help="also write each (env, split)'s learning curves as PNGs into this folder")
    args = p.parse_args(argv)
    unknown = sorted(set(args.methods) - set(FAMILIES))
    if unknown:
        p.error(f"no toy preset for {unknown}; known: {FAMILIES}")
    torch.set_num_threads(1)
    root = Path(args.run_root)
    path = Path(args.results) if args.results else root / "results.json"
    results = json.loads(path.read_text()) if path.is_file() else {}
    steps = dict(zip(args.envs, args.steps_per_task or [ENVS[e][2] for e in args.envs]))
    if not args.table_only:
        root.mkdir(parents=True, exist_ok=True)
        todo = [
            (env, family, seed)
            for env in args.envs
            for seed in args.seeds
            for family in args.methods
            if f"{env}|{family}|{seed}" not in results
        ]
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(args.workers, mp_context=context) as pool:
            jobs = {
                pool.submit(
                    run_one,
                    env,
                    family,
                    seed,
                    steps[env],
                    max(1, steps[env] // args.evals),
                    args.eval_episodes,
                    root,
                ): f"{env}|{family}|{seed}"
                for env, family, seed in todo
            }
            for job in as_completed(jobs):
                key, r = jobs[job], job.result()
                results[key] = r
                with atomic_write(path, "w") as fh:
                    fh.write(json.dumps(results))
                finals = {s: round(rec["overall"]["success_rate"], 3) for s, rec in r["records"].items()}
                print(f"{key}: {r['wall_s']:.0f} s, final success {finals}", flush=True)
    print(table(results, args.methods, args.envs))
    if args.plots:
        for png in plot_curves(results, args.methods, args.envs, Path(args.plots)):
            print(f"wrote {png}")
    return 0


def plot_curves(results: dict, families: list[str], envs: list[str], out: Path) -> list[Path]:
    """Each (env, split)'s learning curves, every method's mean over its seeds, as one PNG per table."""
    keys = [k for k in sorted(results) if k.split("|")[0] in envs and k.split("|")[1] in families]
    records = [(f"{k}|{split}", rec) for k in keys for split, rec in sorted(results[k]["records"].items())]
    out.mkdir(parents=True, exist_ok=True)
    made = []
    for comp in compare([r for _, r in records], names=[n for n, _ in records]):
        png = plot_learning_curves(comp, out / f"{comp.slug}_curves.png")
        if png is not None:
            made.append(png)
    return made


if __name__ == "__main__":
    sys.exit(main())
