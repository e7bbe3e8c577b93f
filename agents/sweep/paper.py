"""The CARE paper's result tables, as printed, for the report's "paper" column.

Source: Sodhani, Zhang & Pineau, "Multi-Task Reinforcement Learning with Context-based
Representations", ICML 2021 (the LaTeX source; each table below is named by its ``\\label``). Every
number is the paper's "best mean over training": the highest mean success over 10 seeds across the
evaluation points (every 10,000 steps per task), with its standard error; ``marked`` is the paper's
``*`` (CARE's improvement over that row is significant, Welch's t-test, p < 0.05). Meta-World v1 and
mtrl's code, so comparable with bcmdp's numbers only under the caveats of docs/fidelity.md.
"""

from __future__ import annotations

from dataclasses import dataclass

CITATION = "Sodhani, Zhang & Pineau, ICML 2021"

MT_SAC = "Multi-task SAC"
MT_SAC_TE = "Multi-task SAC + Task Encoder"
MH_SAC = "Multi-headed SAC"
PCGRAD = "PCGrad"
SOFT_MOD = "Soft Modularization"
FILM = "SAC + FiLM"
CARE = "CARE (SAC + Metadata + ME)"
PER_TASK = "One SAC agent per task (upper bound)"
SAC_ME = "SAC + ME"
SAC_METADATA = "SAC + Metadata"
CARE_MH = "CARE + multi-headed SAC"
CARE_K2 = "CARE with 2 encoders"
CARE_K10 = "CARE with 10 encoders"
CARE_MANUAL = "Manually mapping tasks to encoders"


def care_top(active: int) -> str:
    return f"CARE with 10 encoders, {active} active"


@dataclass(frozen=True)
class PaperRow:
    system: str
    mean: float
    stderr: float
    marked: bool
    """The paper's ``*``: CARE is significantly better than this row."""


@dataclass(frozen=True)
class PaperTable:
    label: str
    """The table's ``\\label`` in the paper's source."""
    env_id: str
    split: str
    steps_per_task: int
    rows: tuple[PaperRow, ...]

    def row(self, system: str) -> PaperRow | None:
        return next((r for r in self.rows if r.system == system), None)

    @property
    def title(self) -> str:
        return f"{CITATION}, table `{self.label}`"


def _rows(*rows: tuple[str, float, float, bool]) -> tuple[PaperRow, ...]:
    return tuple(PaperRow(*r) for r in rows)


TABLES: tuple[PaperTable, ...] = (
    PaperTable("table::mt10::care", "bcmdp/MT10-v0", "all", 2_000_000, _rows(
        (MT_SAC, 0.49, 0.073, True),
        (MT_SAC_TE, 0.54, 0.047, True),
        (MH_SAC, 0.61, 0.036, True),
        (PCGRAD, 0.72, 0.022, True),
        (SOFT_MOD, 0.73, 0.043, False),
        (FILM, 0.75, 0.037, False),
        (CARE, 0.84, 0.051, False),
        (PER_TASK, 0.90, 0.032, False),
    )),
    PaperTable("table::mt10::care_100k", "bcmdp/MT10-v0", "all", 100_000, _rows(
        (MT_SAC, 0.13, 0.022, True),
        (MT_SAC_TE, 0.14, 0.012, True),
        (MH_SAC, 0.17, 0.033, True),
        (PCGRAD, 0.20, 0.032, True),
        (SOFT_MOD, 0.33, 0.036, False),
        (FILM, 0.27, 0.037, True),
        (CARE, 0.36, 0.035, False),
    )),
    PaperTable("table::mt10::care_500k", "bcmdp/MT10-v0", "all", 500_000, _rows(
        (MT_SAC, 0.38, 0.041, True),
        (MT_SAC_TE, 0.42, 0.031, True),
        (MH_SAC, 0.44, 0.045, True),
        (PCGRAD, 0.53, 0.030, True),
        (SOFT_MOD, 0.64, 0.052, False),
        (FILM, 0.57, 0.035, True),
        (CARE, 0.66, 0.028, False),
    )),
    PaperTable("table::mt50::care", "bcmdp/MT50-v0", "all", 2_000_000, _rows(
        (MT_SAC, 0.36, 0.013, True),
        (MT_SAC_TE, 0.40, 0.024, True),
        (MH_SAC, 0.45, 0.064, False),
        (PCGRAD, 0.50, 0.017, False),
        (SOFT_MOD, 0.50, 0.035, False),
        (FILM, 0.40, 0.012, True),
        (CARE, 0.54, 0.031, False),
        (PER_TASK, 0.74, 0.041, False),
    )),
    PaperTable("table::mt50::care_100k", "bcmdp/MT50-v0", "all", 100_000, _rows(
        (MT_SAC, 0.13, 0.0061, True),
        (MT_SAC_TE, 0.28, 0.015, True),
        (MH_SAC, 0.19, 0.0071, True),
        (PCGRAD, 0.21, 0.0068, True),
        (SOFT_MOD, 0.20, 0.023, True),
        (FILM, 0.16, 0.006, True),
        (CARE, 0.40, 0.015, False),
    )),
    PaperTable("table::mt50::care_500k", "bcmdp/MT50-v0", "all", 500_000, _rows(
        (MT_SAC, 0.28, 0.017, True),
        (MT_SAC_TE, 0.37, 0.016, True),
        (MH_SAC, 0.45, 0.064, False),  # the paper prints the same figure at 2M (table::mt50::care)
        (PCGRAD, 0.47, 0.016, False),
        (SOFT_MOD, 0.47, 0.012, False),
        (FILM, 0.30, 0.012, True),
        (CARE, 0.51, 0.036, False),
    )),
    # trained on MT10's other 8 tasks, evaluated on drawer-open and window-open
    PaperTable("table::mt10::heldout", "bcmdp/MT10-ZS-v0", "test", 2_000_000, _rows(
        (PCGRAD, 0.05, 0.076, True),
        (SOFT_MOD, 0.1, 0.089, False),
        (FILM, 0.2, 0.073, False),
        (CARE, 0.3, 0.077, False),
    )),
)  # fmt: skip
"""Every table of the paper that compares methods at a budget: the report sets each method beside its row."""

ABLATIONS: tuple[PaperTable, ...] = (
    PaperTable("table::mt10::ablation_with_metadata_and_ensemble", "bcmdp/MT10-v0", "all", 2_000_000, _rows(
        (SAC_ME, 0.74, 0.043, False),
        (SAC_METADATA, 0.79, 0.041, False),
        (CARE, 0.84, 0.051, False),
    )),
    PaperTable("table::mt50::ablation_with_metadata_and_ensemble", "bcmdp/MT50-v0", "all", 2_000_000, _rows(
        (SAC_ME, 0.44, 0.012, True),
        (SAC_METADATA, 0.48, 0.025, False),
        (CARE, 0.54, 0.031, False),
    )),
    PaperTable("table::mt10_ablations_with_encoders", "bcmdp/MT10-v0", "all", 2_000_000, _rows(
        (CARE_K2, 0.76, 0.043, False),
        (CARE_K10, 0.71, 0.029, True),
        (care_top(2), 0.55, 0.051, True),
        (care_top(4), 0.69, 0.040, True),
        (care_top(6), 0.71, 0.051, True),
        (care_top(8), 0.67, 0.043, True),
        (CARE_MANUAL, 0.80, 0.037, False),
        (CARE, 0.84, 0.051, False),
    )),
    # no table: a figure in the text of section 4.1 (CARE with multi-headed SAC on MT50; the budget,
    # 2M, is inferred from the tables it sits among)
    PaperTable("section 4.1, text", "bcmdp/MT50-v0", "all", 2_000_000, _rows(
        (CARE_MH, 0.61, 0.0287, False),
    )),
)  # fmt: skip
"""The ablations at 2M steps per task (the paper's ablation tables and one figure of its text): rows of
the results page's table of systems, not of the report's comparisons."""

MT_SAC_ONE_HOT = "Multi-task SAC + one-hot id (not in the paper)"
NOT_IN_PAPER = (MT_SAC_ONE_HOT,)
"""Systems the report names although no table of the paper has them."""

SYSTEMS = {
    # the released command of the paper's "Multi-task SAC" row (agent=state_sac: the identity encoder,
    # no task encoder) gives the networks the state alone
    "sac-notask": MT_SAC,
    # Meta-World's MT-SAC appends a one-hot task id: a row the paper does not have
    "sac": MT_SAC_ONE_HOT,
    "sac-te": MT_SAC_TE,
    "mh-sac": MH_SAC,
    "pcgrad": PCGRAD,
    "soft-mod": SOFT_MOD,
    "film": FILM,
    "care": CARE,
    "care-mtrl": CARE,  # the released code's CARE (4 experts on MT10), beside the paper's 6-encoder row
    "care-mlp-critic": CARE,
    "sac-single": PER_TASK,
    "sac-me": SAC_ME,
    "sac-metadata": SAC_METADATA,
    "care-mh": CARE_MH,
    "care-k2": CARE_K2,
    "care-k10": CARE_K10,
    **{f"care-k10-top{k}": care_top(k) for k in (2, 4, 6, 8)},
    "care-manual": CARE_MANUAL,
}
"""Preset family (a preset's name without ``-toy`` / ``-mt10`` / ``-mt50``) -> the system it runs: a row
of the paper's tables, or one of :data:`NOT_IN_PAPER`."""

SUITE_SUFFIXES = ("-toy", "-mt10", "-mt50")


def family(preset: str) -> str:
    """``care-mtrl-mt10`` -> ``care-mtrl``."""
    for suffix in SUITE_SUFFIXES:
        if preset.endswith(suffix):
            return preset.removesuffix(suffix)
    return preset


def paper_table(env_id: str, split: str, steps_per_task: int) -> PaperTable | None:
    """The paper's table for that env id, evaluated split and budget, or None."""
    return next(
        (t for t in TABLES if (t.env_id, t.split, t.steps_per_task) == (env_id, split, steps_per_task)), None
    )


def system(preset: str) -> str | None:
    """The system ``preset`` runs (:data:`SYSTEMS`), or None for a preset of no listed system."""
    return SYSTEMS.get(family(preset))


def paper_row(table: PaperTable | None, preset: str) -> PaperRow | None:
    """The paper's row of ``table`` that ``preset`` runs, or None (no such table, or not that system's
    row: ``sac-*`` is in none)."""
    name = system(preset)
    return table.row(name) if table is not None and name is not None else None
