"""docs/results.md is a page of committed records: its table of the paper's systems, its tables and its
counts are what the records under docs/results/ give, and no doc names a development machine's folders."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from agents.sweep.results import find_runs
from agents.sweep.systems import BEGIN, END
from bcmdp.evaluation import compare
from bcmdp.evaluation.report import markdown

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "results.md"
RECORDS = ROOT / "docs" / "results"
SCRIPT = ROOT / "scripts" / "make_results_table.py"
MACHINE_PATH = re.compile(r"(?<![\w.~-])/(work|root|home|Users|tmp)/\w")


def test_results_page_holds_the_table_the_committed_records_give():
    page = (ROOT / "docs" / "results.md").read_text()
    assert page.count(BEGIN) == 1 and page.count(END) == 1
    assert page.index(BEGIN) < 3000, "the table of systems belongs on the page's first screen"
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--check"], capture_output=True, text=True, cwd=ROOT, check=False
    )
    assert done.returncode == 0, done.stdout + done.stderr


def test_check_fails_on_a_page_that_differs_from_the_records(tmp_path):
    page = tmp_path / "results.md"
    text = (ROOT / "docs" / "results.md").read_text()
    page.write_text(text.replace("(`care-mt10`, 3 seeds)", "(`care-mt10`, 10 seeds)", 1))
    assert page.read_text() != text
    args = [sys.executable, str(SCRIPT), "--page", str(page), "--records", str(RECORDS)]
    done = subprocess.run([*args, "--check"], capture_output=True, text=True, check=False)
    assert done.returncode == 1 and "python scripts/make_results_table.py" in done.stdout
    subprocess.run(args, check=True, capture_output=True)
    assert page.read_text() == text


@pytest.mark.parametrize("record", ["short-budget.json", "zero-shot-3000.json"])
def test_toy_methods_tables_are_the_scripts_tables_of_the_records(record, tmp_path):
    done = subprocess.run(
        [
            sys.executable,
            "scripts/learn_toy_methods.py",
            "--table-only",
            "--results",
            f"docs/results/toy-methods/{record}",
            "--plots",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=True,
    )
    rows = [line for line in done.stdout.splitlines() if line.startswith("| ")]
    page = PAGE.read_text()
    assert len(rows) >= 2 * 14 and not [r for r in rows if r not in page]
    # the curves on the page are the ones the script draws from the record
    committed = RECORDS / "toy-methods" / record.removesuffix(".json")
    drawn = sorted(p.name for p in tmp_path.glob("*.png"))
    assert drawn and drawn == sorted(p.name for p in committed.glob("*.png"))
    assert any(f"results/toy-methods/{committed.name}/{name}" in page for name in drawn)


def test_run_counts_and_times_in_the_prose_are_the_records():
    page = PAGE.read_text()
    walls = [run.wall_time()[0] for run in find_runs(RECORDS / "sweep-toy")]
    assert f"{_runs_and_times(walls)} core-hours" in page
    for name in ("short-budget.json", "zero-shot-3000.json"):
        walls = [v["wall_s"] for v in json.loads((RECORDS / "toy-methods" / name).read_text()).values()]
        assert f"{_runs_and_times(walls)} core-hours" in page


def _runs_and_times(walls: list[float]) -> str:
    return f"{len(walls)} runs of {min(walls):.0f} to {max(walls):.0f} s each, {sum(walls) / 3600:.1f}"


def test_zero_shot_reference_scores_are_the_committed_records():
    """docs/evaluation.md's reference scores on bcmdp/MT10-ZS-v0 are `bcmdp report` of their records."""
    paths = sorted((RECORDS / "mt10-zs-reference").glob("*.json"))
    assert len(paths) == 12  # oracle and random, both splits, seeds 0-2
    md = markdown(compare([json.loads(p.read_text()) for p in paths], names=[str(p) for p in paths]))
    rows = [line for line in md.splitlines() if line.startswith("| ")]
    page = (ROOT / "docs" / "evaluation.md").read_text()
    assert len(rows) == 2 * 3 and not [r for r in rows if r not in page]
    assert "| oracle | 3 | 1.000 ± 0.000 | ref |" in page and "| oracle | 3 | 0.875 ± 0.000 | ref |" in page


def test_no_doc_names_a_development_machines_folders():
    pages = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").rglob("*.md"))]
    found = [
        f"{page.relative_to(ROOT)}:{n}: {line.strip()}"
        for page in pages
        for n, line in enumerate(page.read_text().splitlines(), 1)
        if MACHINE_PATH.search(line)
    ]
    assert not found, "machine paths in docs (write runs/..., or RUN_DIR):\n" + "\n".join(found)


def test_no_committed_record_names_a_machines_folders():
    records = sorted(RECORDS.rglob("*.json"))
    assert len(records) > 100
    found = [str(p.relative_to(ROOT)) for p in records if MACHINE_PATH.search(p.read_text())]
    assert not found, "machine paths in records (agents.sweep export writes them relative):\n" + "\n".join(
        found
    )
