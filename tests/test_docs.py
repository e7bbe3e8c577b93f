"""README and docs examples run; generated pages are up to date.

Every ```python block runs (in order, one namespace per page). Every command of every ```bash block runs
too, in order, one temporary folder per page, with repository paths (``scripts/...``, ``tests/...``)
resolved against the checkout. A trailing comment on a command may mark it:

- ``# slow: DURATION``: not in the default run; run in full with ``-m slow``;
- ``# long: DURATION``: not in the default run; with ``-m slow`` it is started and, if still running
  without error after ``LONG_WINDOW_S``, interrupted with Ctrl-C (SIGINT);
- ``# untested: REASON``: never run (installs packages, needs the network, or runs this suite itself).
"""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
BLOCK = re.compile(r"```python\n(.*?)```", re.S)
BASH_BLOCK = re.compile(r"```bash\n(.*?)```", re.S)
MARK = re.compile(r"\b(slow|long|untested): *(.*)$")
DURATION = re.compile(r"\d[\d.,]* *(s|min|minutes|h|hours|days)\b|\bdays\b")
CPU = re.compile(r"\b(AMD EPYC|Intel Xeon|H100|H200)\b")
"""A machine named: durations differ 3-6x between the project's CPUs (AMX or not) and with their load."""
REPO_PATH = re.compile(r"(?<![\w./-])((?:scripts|benchmarks|tests|examples|sweeps|docs)/[\w./-]*)")
DEFAULT_TIMEOUT_S = 150
"""A command of the default run that takes longer fails: mark it slow with its duration."""
SLOW_TIMEOUT_S = 1200
LONG_WINDOW_S = 60
INTERRUPT_GRACE_S = 120
"""After Ctrl-C (or a timeout), how long a command may take to stop before it is killed."""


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
    assert len(rows) == 31 and [int(r.split("|")[1]) for r in rows] == list(range(1, 32))


@dataclass(frozen=True)
class Command:
    page: str
    text: str
    """The command as a reader pastes it (continuation lines joined), its comment included."""
    mark: str | None
    """``"slow"``, ``"long"``, ``"untested"`` or None (the default run)."""
    note: str
    """What follows the mark: a duration, or the reason it is not run."""


def _comment(line: str) -> str:
    """The trailing comment of a shell line: the text after the first ``#`` outside quotes."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[i + 1 :].strip()
    return ""


def bash_commands(path: Path) -> list[Command]:
    commands = []
    for block in BASH_BLOCK.findall(path.read_text()):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            mark = MARK.search(_comment(line))
            commands.append(
                Command(path.name, line, mark and mark.group(1), mark.group(2).strip() if mark else "")
            )
    return commands


def _resolved(command: str) -> str:
    """The command with its repository paths made absolute (it runs in a temporary folder)."""

    def absolute(match: re.Match) -> str:
        path = ROOT / match.group(1)
        slash = "/" if match.group(1).endswith("/") else ""  # a folder's glob: docs/results/*.json
        return f"{path}{slash}" if path.exists() else match.group(1)

    return REPO_PATH.sub(absolute, command)


def _run_command(command: Command, cwd: Path, timeout: float, interrupt_after: float | None = None) -> None:
    """Run one command with bash in ``cwd``; fail with its output unless it exits 0. With
    ``interrupt_after``, a command still running then (without having failed) is sent Ctrl-C and passes."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["BCMDP_CACHE_DIR"] = str(cwd / ".bcmdp-cache")
    env["MPLBACKEND"] = "Agg"
    proc = subprocess.Popen(
        ["bash", "-o", "pipefail", "-c", _resolved(command.text)],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        output, _ = proc.communicate(timeout=interrupt_after or timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGINT if interrupt_after else signal.SIGKILL)
        try:
            output, _ = proc.communicate(timeout=INTERRUPT_GRACE_S)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            output, _ = proc.communicate()
        if interrupt_after:
            return
        pytest.fail(
            f"{command.page}: `{command.text}` ran past {timeout:.0f} s: give it a smaller budget, or mark "
            f"it `# slow: DURATION`\n{output[-3000:]}"
        )
    assert proc.returncode == 0, (
        f"{command.page}: `{command.text}` exited {proc.returncode}:\n{output[-3000:]}"
    )


BASH_PAGES = [p for p in PAGES if bash_commands(p)]


def test_every_marked_command_says_why_or_how_long():
    commands = [c for page in BASH_PAGES for c in bash_commands(page)]
    for c in commands:
        if c.mark in ("slow", "long"):
            assert DURATION.search(c.note), f"{c.page}: `{c.text}` is marked {c.mark} without a duration"
        elif c.mark == "untested":
            assert len(c.note) > 5, f"{c.page}: `{c.text}` is marked untested without a reason"
    default_run = [c for c in commands if c.mark is None]
    assert len(default_run) >= 10 and {c.page for c in default_run} >= {"README.md", "training.md"}


def test_every_documented_duration_names_the_machine_it_was_measured_on():
    """A command's comment that says how long it takes names the CPU (or GPU) that took that long."""
    unnamed = [
        f"{c.page}: {_comment(c.text)}"
        for page in BASH_PAGES
        for c in bash_commands(page)
        if DURATION.search(_comment(c.text)) and not CPU.search(_comment(c.text))
    ]
    assert not unnamed, "durations without their machine:\n" + "\n".join(unnamed)


@pytest.mark.parametrize(
    "page", [p for p in BASH_PAGES if any(c.mark is None for c in bash_commands(p))], ids=lambda p: p.name
)
def test_page_commands_run(page, tmp_path):
    """The page's unmarked commands, in order, in one folder."""
    for command in bash_commands(page):
        if command.mark is None:
            _run_command(command, tmp_path, DEFAULT_TIMEOUT_S)


@pytest.mark.slow
@pytest.mark.parametrize("page", BASH_PAGES, ids=lambda p: p.name)
def test_page_commands_run_in_full(page, tmp_path):
    """Every command of the page but the untested ones, in order: slow ones in full, long ones for
    ``LONG_WINDOW_S`` and then interrupted."""
    for command in bash_commands(page):
        if command.mark != "untested":
            window = LONG_WINDOW_S if command.mark == "long" else None
            _run_command(command, tmp_path, SLOW_TIMEOUT_S, interrupt_after=window)


def _load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_gallery_is_current():
    result = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "make_gallery.py"), "--check"], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr


@pytest.mark.slow
def test_gallery_frames_match_a_new_rendering():
    """Re-renders all 50 Meta-World frames (about 40 s)."""
    result = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "make_gallery.py"), "--check", "--render"],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr


def test_gallery_check_finds_stale_frames(tmp_path, monkeypatch):
    gallery = _load_script("make_gallery")
    frames = tmp_path / "gallery"
    shutil.copytree(gallery.FRAMES, frames)
    (frames / "reach.png").unlink()
    toy = frames / "mirror-green.png"
    toy.write_bytes(gallery.encode(255 - gallery.decode(toy)))
    page = tmp_path / "gallery.md"
    page.write_text(gallery.PAGE.read_text().replace("Pick up the puck", "Pick up the block"))
    monkeypatch.setattr(gallery, "FRAMES", frames)
    monkeypatch.setattr(gallery, "PAGE", page)
    problems = "\n".join(gallery.check(rerender=False))
    assert "gallery.md differs" in problems
    assert "frames missing: ['reach.png']" in problems
    assert "mirror-green.png is not the toy's rendering" in problems


def test_example_agent_file_is_the_documented_one():
    """examples/my_agents.py holds the class that docs/evaluation.md shows (the commands use the file)."""
    documented = python_blocks(ROOT / "docs" / "evaluation.md")[0]
    shown = documented[documented.index("class MyAgent") : documented.index("\n\n\nresult =")]
    assert shown in (ROOT / "examples" / "my_agents.py").read_text()
