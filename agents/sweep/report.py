"""``python -m agents.sweep report``: the paper's tables from run folders.

Runs are grouped by (env id, evaluated split, budget, experiment), then by everything else that changes
the number: the evaluation protocol and the env settings (rewards, context; records measured
differently never share a table, and copies of one record under other seeds are refused:
``bcmdp.evaluation.compare``); within a table each method is a row and each run one seed. A row gives,
over seeds, the paper's statistic (the best mean over training: the highest mean across evaluation
points, with the standard error there; at the paper's cadence and at the released loop's, from the same
records, ``bcmdp.evaluation.best_cadences``) and the final one (each seed's last evaluation), each with
Welch's t-test against the reference method (the suite's CARE unless told), the IQM of the final
per-task success with its stratified-bootstrap interval, and the paper's own number where the table
matches one of the paper's (:mod:`agents.sweep.paper`). Every statistic comes from ``bcmdp.evaluation``
(one home); this module only arranges them.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.sweep.paper import CARE, NOT_IN_PAPER, PaperTable, family, paper_row, paper_table, system
from agents.sweep.results import ResultsError, Run, find_runs
from bcmdp.evaluation import (
    CADENCE_NAMES,
    FEW_SEEDS,
    FEW_SEEDS_NOTE,
    PAPER_SEEDS,
    Comparison,
    ReportError,
    best_cadences,
    best_figure,
    compare,
    few_seeds,
    mean_stderr,
    plot_learning_curves,
    plot_task_heatmap,
    welch_ttest,
)
from bcmdp.io import atomic_write

BETTER, WORSE = "*", "°"
"""Markers beside a figure: ``*`` the reference is significantly better than this row (the paper's mark);
``°`` this row is significantly better than the reference."""


@dataclass
class Table:
    """One table of the report: a comparison of methods at one env, split, budget and experiment."""

    env_id: str
    split: str
    budget: int
    experiment: str
    comparison: Comparison
    runs: dict[str, list[Run]]
    """Method -> its runs (one per seed)."""
    reference: str | None
    paper: PaperTable | None

    @property
    def title(self) -> str:
        note = self.comparison.settings_note
        return (
            f"{self.env_id.removeprefix('bcmdp/')}, split {self.split!r}, {self.budget:,} steps per task, "
            f"experiment {self.experiment!r}" + (f" ({note})" if note else "")
        )

    @property
    def slug(self) -> str:
        comp = self.comparison
        p = comp.protocol
        name = (
            f"{self.env_id.removeprefix('bcmdp/')}_{self.split}_{self.budget}_{self.experiment}_"
            f"{p['name']}-{comp.episodes_per_task}ep-{p['goals']}" + (f"_{comp.tag}" if comp.tag else "")
        )
        return "".join(c if c.isalnum() or c in "-_" else "-" for c in name)


def default_reference(methods: Sequence[str], presets: Mapping[str, str]) -> str | None:
    """The method the t-tests compare against: the one running the paper's CARE preset family
    (``care``) if present, else the shortest-named CARE variant, else none."""
    cares = [m for m in methods if system(presets[m]) == CARE]
    exact = [m for m in cares if family(presets[m]) == "care" and m == presets[m]]
    pool = exact or cares
    return min(pool, key=lambda m: (len(m), m)) if pool else None


def tables(
    runs: Sequence[Run], reference: str | None = None, include_unfinished: bool = False
) -> list[Table]:
    """Group the runs into the report's tables."""
    groups: dict[tuple, list[tuple[Run, dict[str, Any]]]] = {}
    for run in runs:
        if not (run.finished or include_unfinished):
            continue
        for split, record in run.records.items():
            key = (run.env_id, split, run.budget, run.experiment)
            groups.setdefault(key, []).append((run, record))
    out = []

    def order(key: tuple) -> tuple:  # MT10-v0 before MT10-ZS-v0, the training split before the held-out one
        env_id, split, budget, experiment = key
        return (env_id.lower(), budget, experiment, split == "test", split)

    for (env_id, split, budget, experiment), members in sorted(groups.items(), key=lambda kv: order(kv[0])):
        by_method: dict[str, list[Run]] = {}
        for run, _ in members:
            by_method.setdefault(run.method, []).append(run)
        for method, method_runs in by_method.items():
            seeds = [r.seed for r in method_runs]
            if len(set(seeds)) != len(seeds):
                dup = sorted({s for s in seeds if seeds.count(s) > 1})
                paths = ", ".join(str(r.path) for r in method_runs if r.seed in dup)
                raise ResultsError(
                    f"method {method!r} has several runs of seed(s) {dup} on {env_id} at {budget:,} steps "
                    f"({paths}); report folders that hold each run once"
                )
        records = [{**record, "method": run.method} for run, record in members]
        names = [str(run.path / f"eval-{split}.json") for run, _ in members]
        presets = {run.method: run.preset for run, _ in members}
        try:
            comparisons = compare(records, names=names)
        except ReportError as err:
            raise ResultsError(str(err)) from None
        for comp in comparisons:
            methods = [row.method for row in comp.rows]
            ref = reference if reference in methods else default_reference(methods, presets)
            if reference is not None and reference not in methods:
                ref = None
            paper = paper_table(env_id, split, budget)
            rows = {row.method for row in comp.rows}
            out.append(
                Table(
                    env_id,
                    split,
                    budget,
                    experiment,
                    comp,
                    {m: sorted(rs, key=lambda r: r.seed) for m, rs in by_method.items() if m in rows},
                    ref,
                    paper,
                )
            )
    return out


def _marker(values: Sequence[float], ref_values: Sequence[float] | None) -> tuple[str, float | None]:
    """The significance marker of ``values`` against the reference's, and the p-value (None: untested)."""
    if ref_values is None or len(values) < 2 or len(ref_values) < 2:
        return "", None
    test = welch_ttest(ref_values, values)
    if not test.significant():
        return "", test.pvalue
    return (BETTER if test.statistic > 0 else WORSE), test.pvalue


def _pm(mean: float, se: float, digits: int = 2) -> str:
    return f"{mean:.{digits}f} ± {se:.{digits + 1}f}" if math.isfinite(se) else f"{mean:.{digits}f} ± n/a"


def table_markdown(table: Table) -> list[str]:
    comp = table.comparison
    ref_row = next((r for r in comp.rows if r.method == table.reference), None)
    cadences = best_cadences([r.figures for r in comp.rows])
    header = ["method", "seeds"]
    for cadence in cadences:
        header += [f"best mean over training, {CADENCE_NAMES[cadence]}", "at step"]
    header += ["final", "IQM of final per-task success [95% CI]"]
    scored = {
        m: [r.new_goals[table.split] for r in rs if table.split in r.new_goals]
        for m, rs in table.runs.items()
    }
    with_new_goals = any(scored.values())
    if with_new_goals:
        header.append(NEW_GOALS_HEADER)
    if table.paper is not None:
        header.append(f"paper (`{table.paper.label}`, {PAPER_SEEDS} seeds)")
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    for row in comp.rows:
        final = row.figures["final"]
        is_ref = row is ref_row
        name = f"{row.method} (ref)" if is_ref else row.method
        cells = [name, str(final["n_seeds"])]
        for cadence in cadences:
            best = best_figure(row.figures, cadence)
            ref_best = best_figure(ref_row.figures, cadence) if ref_row and not is_ref else None
            if best is None:
                cells += ["n/a", ""]
                continue
            mark, _ = _marker(best["values"], ref_best["values"] if ref_best else None)
            marks = "".join(f" {m}" for m in (mark, FEW_SEEDS if few_seeds(best) else "") if m)
            cells += [_pm(best["mean"], best["stderr"]) + marks, f"{best['steps_per_task']:,}"]
        ref_final = ref_row.figures["final"]["values"] if ref_row and not is_ref else None
        mark, _ = _marker(final["values"], ref_final)
        cells.append(_pm(final["mean"], final["stderr"]) + (f" {mark}" if mark else ""))
        cells.append(f"{row.iqm:.2f} [{row.iqm_ci[0]:.2f}, {row.iqm_ci[1]:.2f}]")
        if with_new_goals:
            cells.append(_new_goals_cell(scored[row.method], len(table.runs[row.method])))
        if table.paper is not None:
            cells.append(_paper_cell(table.paper, table.runs[row.method][0].preset))
        lines.append("| " + " | ".join(cells) + " |")
    if any(few_seeds(best_figure(r.figures, c)) for r in comp.rows for c in cadences):
        lines += ["", FEW_SEEDS_NOTE]
    if with_new_goals:
        lines += ["", NEW_GOALS_NOTE]
    return lines


NEW_GOALS_HEADER = "final policy on new goals (`metaworld`)"
NEW_GOALS_NOTE = (
    "**On new goals**: each seed's final policy (its `policy.safetensors`) scored by `bcmdp evaluate "
    "--protocol metaworld` (every episode on another of the task's goal variations), mean ± standard error "
    "over the seeds that have that record (`eval-new-goals.json`); `-` where none has."
)


def _new_goals_cell(records: Sequence[Mapping[str, Any]], n_seeds: int) -> str:
    if not records:
        return "-"
    mean, se = mean_stderr([r["overall"]["success_rate"] for r in records])
    return _pm(mean, se) + (f" ({len(records)} of {n_seeds} seeds)" if len(records) < n_seeds else "")


def _paper_cell(paper: PaperTable, preset: str) -> str:
    """The paper's figure for the row ``preset`` runs; the system's name where the paper has no such row."""
    row = paper_row(paper, preset)
    if row is not None:
        return f"{_pm(row.mean, row.stderr)}{' *' if row.marked else ''} ({row.system})"
    name = system(preset)
    return f"none: {name}" if name in NOT_IN_PAPER else ""


def _wall(run: Run) -> str:
    seconds, exact = run.wall_time()
    if seconds is None:
        return "n/a"
    h, rest = divmod(int(round(seconds)), 3600)
    text = f"{h}h{rest // 60:02d}m" if h else f"{rest // 60}m{rest % 60:02d}s"
    return text if exact else f"~{text}"


def _trained_on(run: Run) -> str:
    """Where a run trained, from its ``config.json``'s ``runtimes`` (one per process that trained it):
    the CPU (name, family and model where recorded, its matmul extension) or GPU, and the precision;
    each change of machine with the step it came at, and "not recorded" for steps no stretch covers."""
    stretches = run.config.get("runtimes") or ()
    if not stretches:
        return "not recorded"
    parts: list[list[Any]] = []  # [device name, its matmul extension, precision, cpu_id, from_step]
    for stretch in stretches:
        features = stretch.get("cpu_features") or ()
        isa = (
            None if "gpu" in stretch else next((name for flag, name in _ISAS if flag in features), "no AVX2")
        )
        kind = [
            stretch.get("gpu") or stretch.get("cpu", "CPU"),
            isa,
            stretch.get("precision", "precision not recorded"),
        ]
        if parts and parts[-1][:3] == kind:  # the same kind of machine; an older record may lack its id
            parts[-1][3] = parts[-1][3] or stretch.get("cpu_id")
            continue
        parts.append([*kind, stretch.get("cpu_id"), int(stretch.get("from_step", 0))])
    text = " then ".join(
        ", ".join(x for x in (f"{name} ({ident})" if ident else name, isa, precision) if x)
        + (f" from step {step:,}" if step else "")
        for name, isa, precision, ident, step in parts
    )
    return f"not recorded, then {text}" if parts[0][4] else text


_ISAS = (("amx_tile", "AMX"), ("avx512f", "AVX-512"), ("avx2", "AVX2"))


def _trained_on_line(table: Table) -> str:
    groups: dict[str, dict[str, list[str]]] = {}
    for method, runs in table.runs.items():
        for run in runs:
            groups.setdefault(_trained_on(run), {}).setdefault(method, []).append(f"s{run.seed}")
    where = (
        f"{next(iter(groups))}, every run"
        if len(groups) == 1
        else "; ".join(
            f"{label}: " + ", ".join(f"{m} {' '.join(seeds)}" for m, seeds in methods.items())
            for label, methods in groups.items()
        )
    )
    return f"Where the runs trained (the `runtimes` of their config.json): {where}."


def markdown(tables: Sequence[Table], plots: Mapping[str, Sequence[str]], unfinished: Sequence[Run]) -> str:
    lines = [
        "# Sweep report",
        "",
        "Success is the fraction of evaluation episodes solved at any step, averaged over the split's tasks; "
        "each run is one seed. **Best mean over training**: the highest mean over seeds across evaluation "
        "points, with the standard error over seeds at that point (the CARE paper's statistic; optimistic), "
        "at the paper's stated cadence (every 10,000 steps per task) and at the released code's effective "
        "one (every 30,000: its loop evaluates only at multiples of both its 150-step episodes and 10,000), "
        "both from the same records (at every evaluation where the runs are too short for those); "
        f"`{FEW_SEEDS}`: taken over fewer than the paper's {PAPER_SEEDS} seeds, so biased upward against it. "
        "**Final**: mean ± standard error over seeds of each seed's last evaluation. Markers: `*` the "
        "reference method (ref) is better by Welch's two-sided t-test at p < 0.05 on those per-seed values "
        f"(the paper's mark), `{WORSE}` this method is better than the reference. **IQM**: interquartile "
        "mean of all (seed, task) final success rates with a 95% stratified bootstrap interval (Agarwal et "
        "al. 2021). **Paper**: the paper's best mean ± s.e. over its 10 seeds for the row the preset runs, "
        "its `*` as printed; its runs used Meta-World v1 (see docs/fidelity.md). The paper's \"Multi-task "
        'SAC" is the state-only `sac-notask-*` (its released command gives the network no task input); '
        "`sac-*`, which reads a one-hot task id, is a row the paper does not have.",
    ]
    for table in tables:
        comp = table.comparison
        p = comp.protocol
        lines += ["", f"## {table.title}", ""]
        lines += table_markdown(table)
        lines += [
            "",
            f"Protocol `{p['name']}`: {comp.episodes_per_task} episodes per task of {p['max_episode_steps']} "
            f"steps, goals {p['goals']}"
            + (f", overrides {p['overrides']}" if p.get("overrides") else "")
            + ". Wall time per run (~: from the logs, start-up left out): "
            + "; ".join(
                f"{m} " + ", ".join(f"s{r.seed} {_wall(r)}" for r in runs) for m, runs in table.runs.items()
            )
            + ".",
        ]
        lines.append(_trained_on_line(table))
        if comp.settings_line():
            lines.append(comp.settings_line())
        partial = [r for rs in table.runs.values() for r in rs if not r.finished]
        if partial:
            lines.append(
                "Unfinished (included as asked): "
                + ", ".join(f"{r.method} s{r.seed} at {r.last_step:,} of {r.total_steps:,}" for r in partial)
                + "."
            )
        for name in plots.get(table.slug, ()):
            lines += ["", f"![{name}]({name})"]
    if unfinished:
        lines += ["", "## Runs not reported (short of their budget)", ""]
        lines += [
            f"- {r.path}: {r.method} s{r.seed}, step {r.last_step:,} of {r.total_steps:,}" for r in unfinished
        ]
    return "\n".join(lines) + "\n"


def write_sweep_report(
    roots: Sequence[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    reference: str | None = None,
    include_unfinished: bool = False,
    plots: bool = True,
) -> Path:
    """Read every run folder under ``roots``; write ``report.md`` and its PNGs into ``out_dir``."""
    runs = find_runs(*roots)
    if not runs:
        raise ResultsError(
            f"no run folders (config.json with eval-*.json) under {', '.join(map(str, roots))}"
        )
    found = tables(runs, reference=reference, include_unfinished=include_unfinished)
    unfinished = [] if include_unfinished else [r for r in runs if not r.finished]
    if not found:
        raise ResultsError(
            f"none of the {len(runs)} runs has reached its budget yet; pass --include-unfinished to report "
            "them"
        )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    made: dict[str, list[str]] = {}
    if plots:
        for table in found:
            names = made.setdefault(table.slug, [])
            curve = plot_learning_curves(table.comparison, out / f"{table.slug}_curves.png")
            if curve is not None:
                names.append(curve.name)
            names.append(plot_task_heatmap(table.comparison, out / f"{table.slug}_tasks.png").name)
    md = out / "report.md"
    with atomic_write(md, "w") as fh:
        fh.write(markdown(found, made, unfinished))
    return md
