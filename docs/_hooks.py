"""MkDocs hooks (mkdocs.yml): README.md is the site's home page and CHANGELOG.md its changelog, so each
text has one home in the repository. Links in README.md point into docs/; on the site they are relative
to the home page, which lives in docs/."""

from __future__ import annotations

import re
from pathlib import Path

from mkdocs.structure.files import File, Files

ROOT = Path(__file__).resolve().parents[1]
PAGES = {"index.md": "README.md", "changelog.md": "CHANGELOG.md"}


def on_files(files: Files, config) -> Files:
    for page, source in PAGES.items():
        text = (ROOT / source).read_text()
        if page == "index.md":
            text = re.sub(r"\]\(docs/", "](", text)
        files.append(File.generated(config, page, content=text))
    return files
