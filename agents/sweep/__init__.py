"""Sweeps: a grid of trainer runs (presets x seeds x env ids x splits x budgets x experiments), each a
normal ``agents.train`` run in its own folder, run on Ray (locally or on a cluster), resumable cell by
cell, and reported as the CARE paper's tables.

- :mod:`agents.sweep.grid`: the cells of a grid, from the command line or a TOML file, checked up front;
- :mod:`agents.sweep.state`: what a cell's folder says (finished, resumable, failed) and its state file;
- :mod:`agents.sweep.engine`: the Ray tasks, signals, progress and the summary;
- :mod:`agents.sweep.results`: run folders as results (found anywhere, exported, adopted);
- :mod:`agents.sweep.report` and :mod:`agents.sweep.paper`: the tables, beside the paper's numbers.

The command line is :mod:`agents.sweep.cli` (``python -m agents.sweep``, ``bcmdp-sweep``); see
``docs/sweep.md``.
"""
