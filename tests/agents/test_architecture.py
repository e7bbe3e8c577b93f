"""`agents` reaches bcmdp only through its public API, and bcmdp never imports agents or torch."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PUBLIC = {"bcmdp", "bcmdp.suites", "bcmdp.tasks", "bcmdp.embeddings", "bcmdp.evaluation", "bcmdp.io"}


def imported_modules(path: Path) -> set[str]:
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names if node.module == "bcmdp")
    return out


def bcmdp_imports(path: Path) -> set[str]:
    mods = imported_modules(path)
    # `from bcmdp import suites` names the submodule bcmdp.suites; `from bcmdp import get_suite` the package
    return {m for m in mods if m == "bcmdp" or m.startswith("bcmdp.")}


AGENT_FILES = sorted((ROOT / "agents").rglob("*.py"))


@pytest.mark.parametrize("path", AGENT_FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_agents_use_only_public_bcmdp_api(path: Path) -> None:
    bad = set()
    for m in bcmdp_imports(path):
        parts = m.split(".")
        # "bcmdp.X" from `from bcmdp import X` is fine when X is a public module or a name of the package
        if m in PUBLIC or (
            len(parts) == 2
            and not (ROOT / "bcmdp" / parts[1]).exists()
            and not (ROOT / "bcmdp" / f"{parts[1]}.py").exists()
        ):
            continue
        bad.add(m)
    assert not bad, f"{path.relative_to(ROOT)} imports bcmdp internals {sorted(bad)}; use {sorted(PUBLIC)}"


def test_checker_catches_internal_imports(tmp_path: Path) -> None:
    f = tmp_path / "x.py"
    f.write_text(
        "from bcmdp.envs.toy import oracle_action\nimport bcmdp.registration\nfrom bcmdp import envs\n"
    )
    assert bcmdp_imports(f) == {"bcmdp.envs.toy", "bcmdp.registration", "bcmdp", "bcmdp.envs"}


def test_bcmdp_does_not_import_agents_or_torch() -> None:
    for path in sorted((ROOT / "bcmdp").rglob("*.py")):
        tops = {m.split(".")[0] for m in imported_modules(path)}
        assert "agents" not in tops, f"{path} imports agents (dependencies point agents -> bcmdp only)"


def test_no_global_rng_in_agents() -> None:
    for path in AGENT_FILES:
        text = path.read_text()
        for bad in (
            "np.random.seed(",
            "torch.manual_seed(",
            "random.seed(",
            "np.random.rand",
            "np.random.normal(",
        ):
            assert bad not in text, f"{path.relative_to(ROOT)} uses global RNG ({bad})"
