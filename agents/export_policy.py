"""``python -m agents.export_policy RUN_DIR [OUT]``: a run's agent as a small policy file.

Writes the actor and what it reads (:mod:`agents.policy_file`, safetensors, no pickle) from the run
folder's checkpoint to ``OUT`` (default: ``RUN_DIR/policy.safetensors``), which ``bcmdp evaluate
--policy OUT`` scores like the run itself. ``python -m agents.sweep export`` writes one beside the records
of every run it exports. Exit status: 0 when written, 2 when the run or the output cannot be used, 74
when the file system takes no more data (disk full; nothing is left half-written).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from agents.checkpoint import CheckpointError
from agents.policy_file import POLICY_FILE, export_policy
from bcmdp.io import WRITE_FAILED_EXIT, WriteError, check_writable

PROG = "python -m agents.export_policy"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Export a run's trained actor (and the network it reads) as a small weights-only "
        "policy file that `bcmdp evaluate --policy FILE` loads without unpickling anything.",
    )
    p.add_argument("run", help="a run folder written by agents.train (or its checkpoint.pt)")
    p.add_argument("out", nargs="?", help=f"the file to write (default: RUN/{POLICY_FILE})")
    args = p.parse_args(argv)
    try:
        if args.out is not None:
            check_writable(args.out)
        path = export_policy(args.run, args.out)
    except WriteError as err:
        print(f"{PROG}: error: {err}", file=sys.stderr)
        return WRITE_FAILED_EXIT
    except (CheckpointError, OSError, KeyError, ValueError) as err:
        print(f"{PROG}: error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {path} ({path.stat().st_size / 2**20:.2f} MiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
