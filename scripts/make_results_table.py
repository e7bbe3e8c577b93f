"""Write docs/results.md's first table (every system of the CARE paper's tables: the paper's number and
bcmdp's) from the records committed under docs/results/.

    python scripts/make_results_table.py            # rewrite the table in docs/results.md
    python scripts/make_results_table.py --check    # exit 1 if the page is not what the records give

The table is :func:`agents.sweep.systems.systems_markdown` of every finished run folder under the
records folder, placed between the page's ``systems-table`` markers.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from agents.sweep.results import find_runs
from agents.sweep.systems import replace_block, systems_markdown
from bcmdp.io import atomic_write

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--records", type=Path, default=ROOT / "docs" / "results")
    parser.add_argument("--page", type=Path, default=ROOT / "docs" / "results.md")
    parser.add_argument("--check", action="store_true", help="compare only; exit 1 on a difference")
    args = parser.parse_args(argv)
    page = args.page.read_text()
    new = replace_block(page, systems_markdown(find_runs(args.records)))
    if args.check:
        if new != page:
            print(f"{args.page} is not what the records give; run python scripts/make_results_table.py")
            return 1
        return 0
    if new != page:
        with atomic_write(args.page, "w") as fh:
            fh.write(new)
    print(f"wrote {args.page}" if new != page else f"{args.page} already up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
