"""README and docs examples run; generated pages are up to date."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
BLOCK = re.compile(r"```python\n(.*?)```", re.S)


def python_blocks(path: Path) -> list[str]:
    return BLOCK.findall(path.read_text())


def test_pages_have_examples():
    assert python_blocks(ROOT / "README.md") and python_blocks(ROOT / "docs" / "quickstart.md")


@pytest.mark.parametrize("page", [p for p in PAGES if python_blocks(p)], ids=lambda p: p.name)
def test_page_examples_run(page, tmp_path, monkeypatch):
    """Each page's blocks run in order in one namespace, as a reader would paste them."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("BCMDP_CACHE_DIR", str(tmp_path / "cache"))
    namespace: dict = {"__name__": "__docs__"}
    for i, block in enumerate(python_blocks(page)):
        try:
            exec(compile(block, f"{page.name}[block {i}]", "exec"), namespace)
        except Exception as err:  # pragma: no cover - the message is the point
            raise AssertionError(f"{page.name} block {i} failed: {err!r}\n{block}") from err


def test_generated_pages_are_current():
    result = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "make_env_docs.py"), "--check"],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr


def test_context_figures_and_tables_are_current():
    """docs/contexts.md's similarity tables match the shipped vectors, the pictures exist and still draw."""
    result = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "make_context_figures.py"), "--check"],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stdout + result.stderr


def test_fidelity_table_names_only_switches_that_exist():
    import dataclasses

    from agents.care.config import CAREConfig
    from agents.trainer import TrainConfig

    text = (ROOT / "docs" / "fidelity.md").read_text()
    agent_fields = {f.name for f in dataclasses.fields(CAREConfig)}
    train_flags = {"--" + f.name.replace("_", "-") for f in dataclasses.fields(TrainConfig)}
    named = re.findall(r"--set ([a-z_]+)=", text)
    flags = set(re.findall(r"`(--[a-z-]+)", text)) - {"--set", "--agent"}
    assert len(named) >= 12 and len(flags) >= 8
    assert set(named) <= agent_fields, set(named) - agent_fields
    assert flags <= train_flags, flags - train_flags
    rows = [line for line in text.splitlines() if re.match(r"\| \d+ \|", line)]
    assert len(rows) == 27 and [int(r.split("|")[1]) for r in rows] == list(range(1, 28))
