"""The results page's table of the paper's systems (agents.sweep.systems, scripts/make_results_table.py),
on the records committed under docs/results/."""

from __future__ import annotations

from pathlib import Path

import pytest

from agents.sweep.paper import ABLATIONS, CARE, CARE_MANUAL, MT_SAC, MT_SAC_ONE_HOT, TABLES, care_top, system
from agents.sweep.results import find_runs
from agents.sweep.systems import BEGIN, END, replace_block, systems_markdown

ROOT = Path(__file__).resolve().parents[2]
RECORDS = ROOT / "docs" / "results"


def _cells(md: str) -> dict[str, list[str]]:
    lines = [line for line in md.splitlines() if line.startswith("| ")]
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = {}
    for line in lines[1:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0]] = dict(zip(header[1:], cells[1:], strict=True))
    return rows


def test_each_run_sits_in_its_systems_row_and_its_budgets_column():
    rows = _cells(systems_markdown(find_runs(RECORDS)))
    care = rows[CARE]
    assert care["MT10, 100K"].startswith(
        "paper 0.36 ± 0.035<br>bcmdp 0.37 ± 0.033 † (`care-mt10`, 3 seeds) [a]"
    )
    assert "(`care-mt10+bcmdp-context`, 1 seed) [b]" in care["MT10, 100K"]
    assert care["MT10, 2M"] == "paper 0.84 ± 0.051<br>bcmdp not run"
    assert care["MT10 held out, 2M"] == "paper 0.30 ± 0.077<br>bcmdp not run"
    # the state-only SAC is the paper's multi-task SAC; the one-hot one is a row the paper lacks
    assert rows[MT_SAC]["MT10, 100K"] == (
        "paper 0.13 ± 0.022<br>bcmdp 0.50 ± 0.100 † (`sac-notask-mt10`, 2 seeds) [a]"
    )
    assert rows[MT_SAC]["MT10, 500K"] == "paper 0.38 ± 0.041<br>bcmdp not run"
    assert rows[MT_SAC_ONE_HOT]["MT10, 100K"].startswith(
        "not in the paper<br>bcmdp 0.37 ± 0.067 † (`sac-mt10`"
    )
    assert rows[MT_SAC_ONE_HOT]["MT10, 2M"] == "-"
    # the ablations: their paper figure at 2M, nothing at budgets the paper has no figure for
    assert rows[care_top(2)]["MT10, 2M"] == "paper 0.55 ± 0.051<br>bcmdp not run"
    assert rows[CARE_MANUAL]["MT10, 100K"] == "-"
    # every system of every paper table has a row; toy records never enter
    assert {r.system for t in TABLES + ABLATIONS for r in t.rows} <= set(rows)
    assert not any("toy" in cell for row in rows.values() for cell in row.values())


def test_presets_of_the_ablations_map_to_their_rows():
    assert system("care-k10-top4-mt10") == care_top(4)
    assert system("care-manual-mt10") == CARE_MANUAL
    assert system("sac-mt10") == MT_SAC_ONE_HOT and system("sac-notask-mt10") == MT_SAC


def test_replace_block_refuses_a_page_without_markers():
    with pytest.raises(ValueError, match="systems-table"):
        replace_block("# a page\n", "| t |\n")
    page = f"head\n{BEGIN}\nold\n{END}\ntail\n"
    assert replace_block(page, "new\n") == f"head\n{BEGIN}\nnew\n{END}\ntail\n"
