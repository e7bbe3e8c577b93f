"""The benchmarks' measurement machinery (benchmarks/harness.py, bench_updates.py): the matmul census
records every matmul as dispatched, with its operands' layout, and replays exactly those matmuls; the
goal lines say what a goal leaves to the work beside the matmuls; and bench_updates.py runs as a
script on its default path."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_updates import ceiling_text  # noqa: E402
from harness import MatmulCensus, _Operand  # noqa: E402


def test_census_counts_and_records_the_matmuls_of_a_backward_pass_with_their_layouts():
    w = torch.randn(2, 16, 8, requires_grad=True)
    x = torch.randn(5, 16)
    census = MatmulCensus()
    with census:
        y = torch.bmm(x.expand(2, 5, 16), w)  # a stride-0 member axis, as EnsembleLinear's shared input
        y.sum().backward()  # the weight gradient: a product with a transposed operand
    names = [func.overloadpacket.__name__ for func, _, _ in census.calls]
    assert names == ["bmm", "bmm"]
    assert census.flops[torch.float32] == 2 * (2 * 2 * 5 * 16 * 8)
    forward_args = census.calls[0][1]
    assert forward_args[0] == _Operand((2, 5, 16), (0, 16, 1), torch.float32)
    backward_args = census.calls[1][1]
    assert backward_args[0].stride == (0, 1, 16)  # x transposed, still the expanded view
    made = _Operand.make(backward_args[0], torch.device("cpu"))
    assert made.shape == (2, 16, 5) and made.stride() == (0, 1, 16)
    assert census.summary() == "float32 100%"


def test_replay_runs_each_recorded_matmul_and_sums_their_best_times():
    census = MatmulCensus()
    a, b = torch.randn(64, 32), torch.randn(32, 48)
    with census:
        for _ in range(3):
            torch.mm(a, b)
    seen = []

    class Spy(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func.overloadpacket.__name__ == "mm":
                seen.append((tuple(args[0].shape), tuple(args[1].shape)))
            return func(*args, **(kwargs or {}))

    with Spy():
        best = census.replay(torch.device("cpu"), rounds=2)
    # each call: one warm-up and two timed runs
    assert seen == [((64, 32), (32, 48))] * (3 * 3)
    assert 0 < best.cpu < float("inf") and 0 < best.wall < float("inf")


@pytest.mark.parametrize(
    ("goal", "ceiling", "x", "share", "expect"),
    [
        # matmuls alone at 92 % of peak, 78 % of the update at 1.16x: 1.49x at best; the 85 % goal leaves
        # 1 - 0.85 / 0.92 = 7.6 % and 1.4x leaves 1 - 1.4 / 1.49 = 6 %: the smaller counts
        ((1.4, 0.85), 0.92, 1.16, 0.78, "leaves 6% of the update to everything else (now 22%)"),
        ((1.4, 0.95), 0.92, 1.16, 0.78, "out of reach"),  # more of the peak than the matmuls alone reach
        ((1.6, 0.85), 0.92, 1.16, 0.78, "out of reach"),  # a ratio above the matmuls-only 1.49x
    ],
)
def test_goal_lines_say_what_the_goal_leaves_beside_the_matmuls(goal, ceiling, x, share, expect):
    text = ceiling_text(goal, ceiling, x, share)
    assert expect in text
    assert f"{x / share:.2f}x SB3" in text


def test_bench_updates_runs_end_to_end_on_the_cpu_in_fp32():
    """The script itself, on its default path (no --compile-mode): a function-level import inside it
    once left ``torch`` unbound there, which only a run of the script shows."""
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run(
        [
            sys.executable,
            "benchmarks/bench_updates.py",
            "--methods",
            "sac",
            "--no-bf16",
            "--updates",
            "1",
            "--rounds",
            "1",
        ],
        cwd=root,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    row = next(line for line in done.stdout.splitlines() if line.startswith("sac (fp32)"))
    assert "float32 100%" in row
    updates_per_s = float(row.split()[4])
    assert updates_per_s > 0
    assert "goals (issue 12):" in done.stdout
    assert re.search(r"sac \(fp32\): [\d.]+x SB3 \(goal 1\.4x\)", done.stdout)
