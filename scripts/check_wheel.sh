#!/usr/bin/env bash
# Build the sdist and, from it, the wheel (python -m build); install the wheel into a fresh venv (not
# editable) and check, from a folder outside the repository, what a user of the package needs: the
# import, every env id, the shipped tables, the type marker, and the command-line entry points.
#
#   bash scripts/check_wheel.sh        # about 1-2 minutes; run by .ci/run
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

python -m build --outdir "$work/dist" "$repo" >"$work/build.log" 2>&1 || { cat "$work/build.log"; exit 1; }
ls "$work/dist"
python3 -m venv "$work/venv"
# shellcheck disable=SC1091
. "$work/venv/bin/activate"
python -m pip install --quiet --upgrade pip
wheel=("$work"/dist/bcmdp-*.whl)
pip install --quiet "torch==2.13.0" "${wheel[0]}[metaworld,eval,agents]"

cd "$work"  # nothing of the repository is importable from here
python - "$repo" <<'PY'
import importlib.metadata
import sys
from pathlib import Path

import gymnasium as gym

import bcmdp
from bcmdp.embeddings import embed_tasks, shipped_table
from bcmdp.envs.metaworld import variation_table

repo = Path(sys.argv[1]).resolve()
package = Path(bcmdp.__file__).resolve().parent
assert repo not in package.parents, f"bcmdp imported from the repository ({package}), not the wheel"
assert importlib.metadata.version("bcmdp") == bcmdp.__version__, "metadata and __version__ disagree"
assert (package / "py.typed").is_file(), "py.typed is not installed"
print(f"bcmdp {bcmdp.__version__} from {package}")

for env_id in bcmdp.all_ids():
    kwargs = {"task": "reach"} if env_id == "bcmdp/MT1-v0" else {}
    env = gym.make(env_id, **kwargs)
    obs, info = env.reset(seed=0)
    env.step(env.action_space.sample())
    env.close()
    print(f"{env_id}: built, reset and stepped ({info['task']})")

manifest, table = shipped_table()
rows = embed_tasks(["reach", "pick-place", "reach-red"])
variations = variation_table()
print(f"embedding table: {table.shape} ({manifest['model']}); rows {rows.shape}")
print(f"goal variations: {len(variations)} tasks")
PY
bcmdp list
bcmdp evaluate --policy oracle --env bcmdp/Toy-ZS-v0 --split test --seed 0 --no-progress --out toy.json
bcmdp evaluate --policy oracle --env bcmdp/MT10-ZS-v0 --split test --episodes 2 --steps 150 \
  --vector-strategy sync --no-progress --out mt10.json
# Whole outputs go to files (a pipe into head could end the writer early).
python -m agents.train --help >train-help.txt && head -n 3 train-help.txt
bcmdp-train --list-presets >presets.txt && head -n 3 presets.txt
echo "wheel check passed: ${wheel[0]##*/}"
