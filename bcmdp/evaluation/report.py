"""``bcmdp report``: tables and plots from result records (one record per method and seed).

Records are grouped into *comparisons*: everything that changes the number is the same, namely the env
id, split, task list (an MT1 record's one task included), protocol (name, episodes per task, episode
length, goals) and the env's ``env_settings`` (rewards, their normalisation, the context: which text,
which embedding model and transform). Records that differ in any of those are never put in one table,
since their numbers are not comparable; where two tables differ only in their settings, their titles
say how. Every record is checked on the way in (:func:`bcmdp.evaluation.validate_record`: rates
consistent with the episodes, the split's tasks exactly once, the protocol's episodes run, a learning
curve ending at the final figure), and two records holding the same episodes under seeds that draw
different goals are refused (a copy with its seed edited). Within a comparison, records are grouped by
``method``; each record is one seed. The Markdown table has the paper's shape (method, success mean +-
standard error, significance mark) plus the IQM with its 95% stratified-bootstrap interval and, when
time series are present, the best mean over training at the paper's cadence and the released loop's
(or at every evaluation where the records are too short for those), labelled as such, with
``stats.FEW_SEEDS`` beside each taken over fewer seeds than the paper's.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bcmdp._errors import unknown
from bcmdp.evaluation import stats
from bcmdp.evaluation.protocol import variation_schedule
from bcmdp.evaluation.records import load_result, validate_record
from bcmdp.io import atomic_write

BOOTSTRAP_REPS = 2000
_LINESTYLES = ("-", "--", "-.", ":")
_Y_LOW = -0.04
"""Plots of rates start a little below 0, so a bar top, curve or profile at 0 is not hidden by the axis."""


@dataclass
class MethodRow:
    method: str
    records: list[Mapping[str, Any]]
    figures: dict[str, Any] = field(default_factory=dict)
    scores: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    """``(seeds x tasks)`` final success rates (``stats.score_matrix``)."""
    tasks: list[str] = field(default_factory=list)
    iqm: float = math.nan
    iqm_ci: tuple[float, float] = (math.nan, math.nan)
    pvalue: float | None = None
    significant: bool = False


SETTINGS_SHOWN = ("reward_version", "normalize_reward", "context", "descriptions", "embedding_model",
                  "embedding_transform")  # fmt: skip
"""The ``env_settings`` a report prints beside each table (the others are hashes of these, or repeat
the protocol)."""


class ReportError(ValueError):
    """Records that cannot be reported as given; the message names them and the fix."""


@dataclass
class Comparison:
    """Every method's records for one (env id, split, task list, protocol, env settings)."""

    env_id: str
    split: str
    protocol: dict[str, Any]
    rows: list[MethodRow]
    reference: str | None = None
    tasks: tuple[str, ...] = ()
    env_settings: dict[str, Any] = field(default_factory=dict)
    """The records' ``env_settings`` (equal for all of them)."""
    distinct: tuple[str, ...] = ()
    """The settings in which this comparison differs from another of the same report with the same id,
    split, tasks and protocol (named in the title)."""
    tag: str = ""
    """A short hash of the settings when another comparison of the report would share the slug."""

    @property
    def episodes_per_task(self) -> int:
        """Episodes per task, as the records ran them (checked against their protocol on the way in)."""
        return int(self.rows[0].records[0]["tasks"][0]["episodes"])

    @property
    def settings_note(self) -> str:
        """The settings that tell this comparison from its neighbours, e.g. ``descriptions 'bcmdp'``."""
        return ", ".join(f"{k} {_setting(self.env_settings.get(k))}" for k in self.distinct)

    @property
    def title(self) -> str:
        p = self.protocol
        task = f" (task {self.tasks[0]})" if len(self.tasks) == 1 else ""
        note = f"; {self.settings_note}" if self.distinct else ""
        return (
            f"{self.env_id}{task}, split {self.split!r}: protocol {p['name']!r} ({self.episodes_per_task} "
            f"episodes per task, {p['max_episode_steps']} steps, goals {p['goals']}{note})"
        )

    @property
    def slug(self) -> str:
        task = f"_{self.tasks[0]}" if len(self.tasks) == 1 else ""
        tag = f"_{self.tag}" if self.tag else ""
        name = f"{self.env_id.removeprefix('bcmdp/')}{task}_{self.split}_{self.protocol['name']}{tag}"
        return "".join(c if c.isalnum() or c in "-_" else "-" for c in name)

    def settings_line(self) -> str:
        """The env settings every record of the comparison was measured with, in one line."""
        shown = [f"{k} {_setting(self.env_settings[k])}" for k in SETTINGS_SHOWN if k in self.env_settings]
        return f"Env settings (every record): {', '.join(shown)}." if shown else ""


def _setting(value: Any) -> str:
    if isinstance(value, list | tuple):
        return "[" + ", ".join(map(str, value)) + "]"
    if isinstance(value, str) and len(value) == 64 and all(c in "0123456789abcdef" for c in value):
        return value[:12]  # a sha256
    return repr(value) if isinstance(value, str) else str(value)


def _settings_key(record: Mapping[str, Any]) -> str:
    return json.dumps(record.get("env_settings") or {}, sort_keys=True)


def _base_key(record: Mapping[str, Any]) -> tuple:
    """What changes the number, but for the env settings."""
    p = record["protocol"]
    return (
        record["env_id"],
        record["split"],
        p["name"],
        p["episodes_per_task"],
        p["max_episode_steps"],
        p["goals"],
        tuple(sorted(t["task"] for t in record["tasks"])),
    )


def comparison_key(record: Mapping[str, Any]) -> tuple:
    """Everything that changes a record's number: records share a table exactly when their keys are equal."""
    return (*_base_key(record), _settings_key(record))


def _episodes(record: Mapping[str, Any]) -> tuple:
    """A record's per-episode data: each task's goal variations, successes and returns."""
    return tuple(
        (t["task"], tuple(t["variations"]), tuple(t["successes"]), tuple(t["returns"]))
        for t in sorted(record["tasks"], key=lambda t: t["task"])
    )


def _schedule(record: Mapping[str, Any]) -> list[list[int]]:
    """The goal variations the protocol draws for the record's seed."""
    p = record["protocol"]
    ids = [t["task_id"] for t in record["tasks"]]
    return variation_schedule(ids, p["episodes_per_task"], record["seed"], p["goals"]).tolist()


def _check_copies(records: Sequence[Mapping[str, Any]], names: Sequence[str]) -> None:
    """Refuse two records with the same episodes under seeds that draw different goals: one is a copy of
    the other with its seed edited (seeds that draw the same goals may give the same episodes, as a
    deterministic policy does on one task with fixed goals)."""
    seen: dict[tuple, int] = {}
    for i, rec in enumerate(records):
        j = seen.setdefault(_episodes(rec), i)
        other = records[j]
        if j != i and other["seed"] != rec["seed"] and _schedule(other) != _schedule(rec):
            raise ReportError(
                f"{names[j]} (seed {other['seed']}) and {names[i]} (seed {rec['seed']}) hold the same "
                "episodes (every task's goal variations, successes and returns), although the two seeds draw "
                "different goals: one is a copy of the other with its seed changed. Report each evaluation "
                "once"
            )


def _distinguish(comparisons: list[Comparison]) -> None:
    """Name, in the titles, the settings that tell apart comparisons of the same id, split and protocol,
    and tag their slugs so their plots do not overwrite each other."""
    by_base: dict[tuple, list[Comparison]] = {}
    for comp in comparisons:
        by_base.setdefault(_base_key(comp.rows[0].records[0]), []).append(comp)
    for group in by_base.values():
        if len(group) < 2:
            continue
        keys = sorted({k for c in group for k in c.env_settings})
        differ = [k for k in keys if len({json.dumps(c.env_settings.get(k)) for c in group}) > 1]
        shown = [k for k in differ if k in SETTINGS_SHOWN]
        readable = [k for k in differ if not k.endswith("_sha256")]
        for comp in group:
            comp.distinct = tuple(shown or readable or differ)
            comp.tag = hashlib.sha256(json.dumps(comp.env_settings, sort_keys=True).encode()).hexdigest()[:8]


def compare(
    records: Sequence[Mapping[str, Any]],
    reference: str | None = None,
    seed: int = 0,
    names: Sequence[str] | None = None,
) -> list[Comparison]:
    """Group records into comparisons and compute every figure of the report. ``names`` (e.g. their
    files) are what errors call the records; a :class:`ReportError` refuses records that do not make a
    table."""
    if names is None:
        names = [f"record {i} ({r.get('method')!r})" for i, r in enumerate(records)]
    for rec, name in zip(records, names):
        try:
            validate_record(rec)
        except ValueError as err:
            raise ReportError(f"{name}: {err}") from None
    groups: dict[tuple, dict[str, list[Mapping[str, Any]]]] = {}
    members: dict[tuple, list[int]] = {}
    for i, rec in enumerate(records):
        key = comparison_key(rec)
        groups.setdefault(key, {}).setdefault(rec["method"], []).append(rec)
        members.setdefault(key, []).append(i)
    methods_seen = sorted({rec["method"] for rec in records})
    if reference is not None and reference not in methods_seen:
        raise unknown("reference method", reference, methods_seen)
    out = []
    for key, methods in groups.items():
        _check_copies([records[i] for i in members[key]], [names[i] for i in members[key]])
        first = next(iter(methods.values()))[0]
        rows = []
        for method, recs in methods.items():
            seeds = [r["seed"] for r in recs]
            if len(set(seeds)) != len(seeds):
                dup = sorted({s for s in seeds if seeds.count(s) > 1})
                raise ReportError(
                    f"method {method!r} has several records for seed(s) {dup} in {key[0]} {key[1]!r}; pass "
                    "each seed once (or give the runs different --method names)"
                )
            row = MethodRow(method, sorted(recs, key=lambda r: r["seed"]))
            row.figures = stats.final_and_best(row.records)
            row.scores, row.tasks = stats.score_matrix(row.records)
            row.iqm = stats.iqm(row.scores)
            row.iqm_ci = stats.stratified_bootstrap_ci(row.scores, reps=BOOTSTRAP_REPS, seed=seed)
            rows.append(row)
        rows.sort(key=lambda r: -r.figures["final"]["mean"])
        ref = reference if reference in methods else rows[0].method
        ref_row = next(r for r in rows if r.method == ref)
        for row in rows:
            if row is ref_row:
                continue
            a, b = ref_row.figures["final"]["values"], row.figures["final"]["values"]
            if len(a) >= 2 and len(b) >= 2:
                test = stats.welch_ttest(a, b)
                row.pvalue, row.significant = test.pvalue, test.significant()
        tasks = tuple(t["task"] for t in first["tasks"])
        settings = dict(first.get("env_settings") or {})
        out.append(Comparison(key[0], key[1], dict(first["protocol"]), rows, ref, tasks, settings))
    _distinguish(out)
    return out


_MARKDOWN_SPECIAL = "\\`*_[]<>|~"
"""Characters that would format or break a table cell (emphasis, code, links, HTML, the cell bar)."""


def _md(text: str) -> str:
    """``text`` as literal Markdown (a method named ``a|b`` or ``**x**`` must not break the table)."""
    return "".join("\\" + c if c in _MARKDOWN_SPECIAL else c for c in str(text))


def _seeds(n: int) -> str:
    return f"{n} seed" if n == 1 else f"{n} seeds"


def _pm(mean: float, se: float) -> str:
    return f"{mean:.3f} ± {se:.3f}" if math.isfinite(se) else f"{mean:.3f} ± n/a"


def _best_cell(best: Mapping[str, Any]) -> str:
    few = f" {stats.FEW_SEEDS}" if stats.few_seeds(best) else ""
    return f"{_pm(best['mean'], best['stderr'])}{few} ({best['steps_per_task']})"


def markdown(comparisons: Sequence[Comparison], plots: Mapping[str, Sequence[str]] | None = None) -> str:
    """The report as Markdown: one section and table per comparison."""
    lines = ["# Evaluation report", ""]
    lines.append(
        "Success is the fraction of episodes solved at any step, averaged over the split's tasks; each "
        "record is one seed. **final**: mean ± standard error over seeds of each seed's last evaluation. "
        "**best mean over training**: the highest mean over seeds across evaluation points (the CARE paper's "
        "figure; optimistic, shown only where time series exist), at the paper's cadence (every 10,000 steps "
        "per task) and at the released code's effective one (every 30,000: its loop evaluates only at "
        "multiples of both its 150-step episodes and 10,000), both from the same records, or at every "
        f"evaluation where the records are too short for those; `{stats.FEW_SEEDS}`: over fewer than the "
        f"paper's {stats.PAPER_SEEDS} seeds, so biased upward against its figure. **IQM**: interquartile "
        "mean of all (seed, task) success rates with a 95% stratified bootstrap interval "
        f"({BOOTSTRAP_REPS} resamples, Agarwal et al. 2021). `*`: Welch's two-sided t-test against the "
        "reference method (marked ref) on the final per-seed success gives p < 0.05."
    )
    for comp in comparisons:
        lines += ["", f"## {comp.title}", ""]
        cadences = stats.best_cadences([r.figures for r in comp.rows])
        header = ["method", "seeds", "success (final, mean ± stderr)", "sig.", "p vs ref"]
        header += [f"best mean over training, {stats.CADENCE_NAMES[c]} (steps/task)" for c in cadences]
        header.append("IQM [95% CI]")
        lines.append("| " + " | ".join(header) + " |")
        lines.append("|" + "|".join(["---"] * len(header)) + "|")
        for row in comp.rows:
            final = row.figures["final"]
            if row.method == comp.reference:
                mark, pval = "ref", ""
            else:
                mark = "*" if row.significant else ""
                pval = f"{row.pvalue:.3g}" if row.pvalue is not None else "n/a (< 2 seeds)"
            cells = [_md(row.method), str(final["n_seeds"]), _pm(final["mean"], final["stderr"]), mark, pval]
            for cadence in cadences:
                best = stats.best_figure(row.figures, cadence)
                cells.append(_best_cell(best) if best else "n/a")
            cells.append(f"{row.iqm:.3f} [{row.iqm_ci[0]:.3f}, {row.iqm_ci[1]:.3f}]")
            lines.append("| " + " | ".join(cells) + " |")
        p = comp.protocol
        overrides = p.get("overrides") or {}
        if any(stats.few_seeds(stats.best_figure(r.figures, c)) for r in comp.rows for c in cadences):
            lines += ["", stats.FEW_SEEDS_NOTE]
        lines += [
            "",
            f"Protocol `{p['name']}`"
            + (f" with overrides {overrides}" if overrides else "")
            + f": {comp.episodes_per_task} episodes per task of {p['max_episode_steps']} steps, goals "
            f"{p['goals']}, success at any step.",
        ]
        if comp.settings_line():
            lines.append(_md(comp.settings_line()))
        first = comp.rows[0].records[0]
        vers = ", ".join(f"{k} {v}" for k, v in first["versions"].items() if v)
        lines.append(f"Versions (first record): {vers}; embedding {first['embedding_model'].get('model')}.")
        for name in (plots or {}).get(comp.slug, ()):
            lines += ["", f"![{name}]({name})"]
    return "\n".join(lines) + "\n"


# -- plots ---------------------------------------------------------------------------------------------


def _note(comp: Comparison) -> str:
    """The settings that tell the plot's comparison from another of the report: its title's second line."""
    return f"\n{comp.settings_note}" if comp.distinct else ""


def _pyplot() -> Any:
    import matplotlib

    if os.environ.get("MPLBACKEND") is None:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _fit_layout(fig: Any, ax: Any) -> None:
    """``tight_layout``, with the figure widened until the axes' title fits over the axes: over narrow
    axes (few tasks, a wide legend beside them) a centred title ran past the figure's left edge and was
    cut off ("ask success: ...")."""
    fig.tight_layout()
    overflow = ax.title.get_window_extent().width - ax.get_window_extent().width
    if overflow > 0:
        fig.set_figwidth(fig.get_figwidth() + overflow / fig.dpi + 0.2)
        fig.tight_layout()


def _text_width(labels: Sequence[str]) -> float:
    """Inches that the longest of ``labels`` takes beside the axes at the plots' font size, so that a
    long method name widens the figure instead of squeezing its axes."""
    return 0.6 + 0.075 * max((len(label) for label in labels), default=0)


def _save(plt: Any, fig: Any, path: Path) -> None:
    """Write the figure as a PNG atomically (a killed report leaves the old plot or the new one)."""
    with atomic_write(path) as fh:
        fig.savefig(fh, format="png", dpi=110)
    plt.close(fig)


def plot_task_success(comp: Comparison, path: Path) -> Path:
    """Grouped bars: per-task success (mean over seeds, standard-error whiskers), one colour per method."""
    plt = _pyplot()
    tasks = comp.rows[0].tasks
    n_methods = len(comp.rows)
    width = 0.8 / n_methods
    fig, ax = plt.subplots(figsize=(max(6.0, 0.55 * len(tasks) * max(1, n_methods) ** 0.5 + 2), 4.2))
    x = np.arange(len(tasks))
    for k, row in enumerate(comp.rows):
        cols = [row.tasks.index(t) for t in tasks]
        scores = row.scores[:, cols]
        mean = scores.mean(axis=0)
        se = scores.std(axis=0, ddof=1) / np.sqrt(len(scores)) if len(scores) > 1 else None
        pos = x + (k - (n_methods - 1) / 2) * width
        bars = ax.bar(pos, mean, width, yerr=se, capsize=2, label=f"{row.method} ({_seeds(len(scores))})")
        # a line on each bar's top, so a success of 0 shows as a bar of no height rather than nothing
        colour = bars.patches[0].get_facecolor()
        ax.hlines(mean, pos - width / 2, pos + width / 2, colors=colour, linewidth=2.5)
    ax.axhline(0.0, color="0.5", linewidth=0.8)
    ax.set_xticks(x, tasks, rotation=45, ha="right")
    ax.set_ylim(_Y_LOW, 1.05)
    ax.set_xlabel("task")
    ax.set_ylabel("success rate (mean over seeds ± stderr)")
    ax.set_title(f"Per-task success: {comp.env_id} ({comp.split}, {comp.protocol['name']}){_note(comp)}")
    ax.legend(title="method", fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(axis="y", alpha=0.3)
    _fit_layout(fig, ax)
    _save(plt, fig, path)
    return path


def plot_learning_curves(comp: Comparison, path: Path) -> Path | None:
    """Mean success over seeds against env steps per task, with a standard-error band; None without data."""
    found = [(row, stats.learning_curves(row.records)) for row in comp.rows]
    curves = [(row, c) for row, c in found if c is not None]
    if not curves:
        return None
    plt = _pyplot()
    labels = [f"{row.method} ({_seeds(len(success))})" for row, (_, success) in curves]
    fig, ax = plt.subplots(figsize=(max(7.5, 4.5 + _text_width(labels)), 4.2))
    for k, ((_, (steps, success)), label) in enumerate(zip(curves, labels)):
        mean = success.mean(axis=0)
        style = _LINESTYLES[k % len(_LINESTYLES)]
        line = ax.plot(steps, mean, style, marker="o", markersize=3, linewidth=1.8, label=label)[0]
        if len(success) > 1:
            se = success.std(axis=0, ddof=1) / np.sqrt(len(success))
            ax.fill_between(steps, mean - se, mean + se, color=line.get_color(), alpha=0.2)
    ax.set_ylim(_Y_LOW, 1.05)  # a curve at 0 stays above the axis
    ax.set_xlabel("environment steps per task")
    ax.set_ylabel("mean success rate (± stderr over seeds)")
    ax.set_title(f"Learning curves: {comp.env_id} ({comp.split}){_note(comp)}")
    ax.legend(title="method", fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(alpha=0.3)
    _fit_layout(fig, ax)
    _save(plt, fig, path)
    return path


def plot_task_heatmap(comp: Comparison, path: Path) -> Path:
    """A methods x tasks grid of final success (mean over seeds), each cell written in."""
    plt = _pyplot()
    tasks = comp.rows[0].tasks
    grid = np.array([row.scores[:, [row.tasks.index(t) for t in tasks]].mean(axis=0) for row in comp.rows])
    labels = [f"{row.method} ({len(row.records)})" for row in comp.rows]
    width = max(5.0, 0.55 * len(tasks) + 3.0, 0.55 * len(tasks) + 0.9 + _text_width(labels))
    height = max(2.2, 0.42 * len(labels) + 1.6) + (0.4 if comp.distinct else 0.0)  # a second title line
    fig, ax = plt.subplots(figsize=(width, height))
    image = ax.imshow(grid, vmin=0.0, vmax=1.0, cmap="viridis", aspect="auto")
    for i in range(grid.shape[0]):
        for j in range(grid.shape[1]):
            ax.text(j, i, f"{grid[i, j]:.2f}", ha="center", va="center", fontsize=7,
                    color="black" if grid[i, j] > 0.6 else "white")  # fmt: skip
    ax.set_xticks(np.arange(len(tasks)), tasks, rotation=45, ha="right")
    ax.set_yticks(np.arange(len(labels)), labels)
    ax.set_xlabel("task")
    ax.set_ylabel("method (seeds)")
    ax.set_title(f"Final success per task, mean over seeds: {comp.env_id} ({comp.split}){_note(comp)}")
    fig.colorbar(image, ax=ax, label="success rate", fraction=0.04, pad=0.02)
    _fit_layout(fig, ax)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_performance_profile(comp: Comparison, path: Path, seed: int = 0) -> Path:
    """Fraction of (seed, task) success rates above each threshold, with 95% stratified-bootstrap bands."""
    plt = _pyplot()
    taus = np.linspace(0.0, 1.0, 101)
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for k, row in enumerate(comp.rows):
        profile = stats.performance_profile(row.scores, taus)
        style = _LINESTYLES[k % len(_LINESTYLES)]
        width = 2.6 - 0.5 * (k % 3)  # overlapping curves stay visible
        label = f"{row.method} ({_seeds(len(row.scores))})"
        line = ax.plot(taus, profile, style, label=label, drawstyle="steps-post", linewidth=width)[0]
        low, high = stats.performance_profile_ci(row.scores, taus, seed=seed)
        ax.fill_between(taus, low, high, color=line.get_color(), alpha=0.2, step="post")
    ax.set_xlim(0, 1)
    ax.set_ylim(_Y_LOW, 1.05)
    ax.set_xlabel("success-rate threshold τ")
    ax.set_ylabel("fraction of (seed, task) runs with success > τ")
    ax.set_title(f"Performance profile: {comp.env_id} ({comp.split}){_note(comp)}")
    ax.legend(title="method (95% CI band)", fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(alpha=0.3)
    _fit_layout(fig, ax)
    _save(plt, fig, path)
    return path


def write_report(
    paths: Sequence[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    reference: str | None = None,
    plots: bool = True,
    seed: int = 0,
) -> Path:
    """Read result files, write ``report.md`` (and PNG plots) into ``out_dir``; returns the Markdown path."""
    if not paths:
        raise ValueError("no result files given; pass one or more files written by `bcmdp evaluate`")
    records = [load_result(p) for p in paths]
    comparisons = compare(records, reference=reference, seed=seed, names=[str(p) for p in paths])
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    made: dict[str, list[str]] = {}
    if plots:
        for comp in comparisons:
            names = made.setdefault(comp.slug, [])
            names.append(plot_task_success(comp, out / f"{comp.slug}_tasks.png").name)
            curve = plot_learning_curves(comp, out / f"{comp.slug}_curves.png")
            if curve is not None:
                names.append(curve.name)
            names.append(plot_performance_profile(comp, out / f"{comp.slug}_profile.png", seed=seed).name)
    md = out / "report.md"
    with atomic_write(md, "w") as f:
        f.write(markdown(comparisons, made))
    return md
