"""README and docs examples run; generated pages are up to date."""

from __future__ import annotations

import importlib.util
import re
import shutil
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
