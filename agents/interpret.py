"""Interpretability figures of a trained CARE agent (the CARE paper's Figure 5 and its attention maps).

- ``attention.png``: each task's attention weights over the k encoders (rows sum to 1). With the
  paper's dot-product attention the weights depend on the state too, so each row is the mean over
  states from that task's replay ring (tasks with no data, e.g. held-out ones, use states pooled over
  all tasks).
- ``similarity.png``: cosine similarity between tasks of (left) the pretrained language embeddings,
  the context encoder's input, and (right) the learned context representations ``z_context``.
- ``interpret.json``: the matrices behind both figures.

At the end of ``agents.train`` these land in the run folder; from a checkpoint::

    python -m agents.interpret RUN_DIR [--out FOLDER]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from agents.checkpoint import CheckpointError, checkpoint_path, to_numpy
from agents.envs import train_suite
from agents.policy import load_agent
from bcmdp.context import TaskContexts
from bcmdp.embeddings import cosine_similarity
from bcmdp.io import atomic_write

MAX_STATES = 256
"""States per task averaged over for the attention map."""


def buffer_states(state: Any, size: Any, max_states: int = MAX_STATES) -> dict[int, np.ndarray]:
    """``{task_id: (M, S) states}`` from a replay buffer's ``(n_tasks, capacity, S)`` rings (evenly spaced
    over each filled ring, so no random generator is touched)."""
    state, size = np.asarray(state), np.asarray(size)
    out = {}
    for task_id, n in enumerate(size):
        n = int(n)
        if n:
            idx = np.linspace(0, n - 1, min(n, max_states)).astype(np.int64)
            out[task_id] = state[task_id, idx].astype(np.float32)
    return out


CONTEXT_KEYWORDS = ("descriptions", "embedding_model", "embedding_transform")
"""The env keywords that decide the language embedding an agent read."""


def suite_embeddings(suite: Any, context: Mapping[str, Any] | None = None) -> np.ndarray:
    """The language embedding of every task of ``suite`` (held-out ones included), ``(n_tasks, D)``, as
    an env built with the ``context`` keywords (``descriptions``, ``embedding_model``,
    ``embedding_transform``) serves it."""
    kwargs = {k: v for k, v in (context or {}).items() if k in CONTEXT_KEYWORDS and v is not None}
    return np.asarray(TaskContexts(suite, context=("task_id", "embedding"), **kwargs).embeddings)


def interpret(
    agent: Any,
    suite: Any,
    states: dict[int, np.ndarray] | None = None,
    context: Mapping[str, Any] | None = None,
) -> dict:
    """The matrices of the figures: ``tasks``, ``pretrained_similarity`` and, for CARE,
    ``context_similarity`` and ``attention`` (``n_tasks x k``)."""
    table = suite_embeddings(suite, context)
    out: dict[str, Any] = {
        "tasks": list(suite.tasks),
        "pretrained_similarity": cosine_similarity(table).tolist(),
    }
    encoder = agent.encoder
    if hasattr(encoder, "context_representations"):
        z = encoder.context_representations(table)
        out["context_similarity"] = cosine_similarity(z).tolist()
    attention = attention_map(agent, table, states)
    if attention is not None:
        out["attention"] = attention.tolist()
        out["attention_states"] = (
            "replay states of each task (pooled for tasks without data)" if states else "zero state"
        )
    return out


def attention_map(
    agent: Any, table: np.ndarray, states: dict[int, np.ndarray] | None = None
) -> np.ndarray | None:
    """Each task's attention over the k encoders, ``(n_tasks, k)``, for the rows of the embedding
    ``table`` (:func:`suite_embeddings`), averaged over ``states`` of that task (``{task_id: (M, S)}``;
    tasks without states use states pooled over all tasks, or the zero state when there are none);
    ``None`` for an agent without attention."""
    encoder = agent.encoder
    if not hasattr(encoder, "attention_weights"):
        return None
    states = states or {}
    pooled = np.concatenate(list(states.values())) if states else None
    if pooled is not None and len(pooled) > MAX_STATES:
        pooled = pooled[np.linspace(0, len(pooled) - 1, MAX_STATES).astype(np.int64)]
    rows = []
    for task_id in range(len(table)):
        s = states.get(task_id, pooled)
        s = None if s is None else s[None]
        rows.append(encoder.attention_weights(table[task_id : task_id + 1], s, task_ids=[task_id])[0])
    return np.stack(rows)


LABELLED_CELLS = 150
"""Heatmaps with at most this many cells print each cell's value."""


def _heatmap(
    ax: Any, matrix: np.ndarray, rows: Sequence[str], cols: Sequence[str], title: str, **kw: Any
) -> Any:
    im = ax.imshow(matrix, aspect="auto", **kw)
    ax.set_xticks(range(len(cols)), cols, rotation=60, ha="right", fontsize=8)
    ax.set_yticks(range(len(rows)), rows, fontsize=8)
    ax.set_title(title, fontsize=10)
    if len(rows) * len(cols) <= LABELLED_CELLS:
        size = 8 if max(len(rows), len(cols)) <= 12 else 6.5
        for i in range(matrix.shape[0]):
            for j in range(matrix.shape[1]):
                r, g, b, _ = im.cmap(im.norm(matrix[i, j]))
                ink = "black" if 0.299 * r + 0.587 * g + 0.114 * b > 0.5 else "white"  # legible on any cell
                ax.text(j, i, f"{matrix[i, j]:.2f}", ha="center", va="center", fontsize=size, color=ink)
    return im


def write_figures(
    agent: Any,
    suite: Any,
    out_dir: str | Path,
    states: dict[int, np.ndarray] | None = None,
    context: Mapping[str, Any] | None = None,
) -> list[Path]:
    """Write ``interpret.json`` and, for an agent with a context encoder (CARE), ``attention.png`` and
    (with two or more tasks) ``similarity.png`` to ``out_dir``; returns the paths written."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data = interpret(agent, suite, states, context)
    tasks = data["tasks"]
    written = []
    with atomic_write(out_dir / "interpret.json", "w") as fh:
        fh.write(json.dumps(data, indent=1))
    written.append(out_dir / "interpret.json")

    # The similarity figure compares the pretrained embeddings with what the agent learned from them;
    # an agent without a context encoder (SAC and its id baselines), or a single task, has nothing to show.
    if "context_similarity" in data and len(tasks) > 1:
        panels = [
            ("pretrained task embeddings", data["pretrained_similarity"]),
            ("learned context representations z_context", data["context_similarity"]),
        ]
        size = max(4.5, 0.45 * len(tasks) + 2)
        fig, axes = plt.subplots(1, len(panels), figsize=(size * len(panels), size), squeeze=False)
        for ax, (title, m) in zip(axes[0], panels):
            im = _heatmap(
                ax, np.asarray(m), tasks, tasks, f"cosine similarity: {title}", vmin=-1, vmax=1, cmap="RdBu_r"
            )
        fig.subplots_adjust(wspace=0.45)  # room for the second panel's task labels
        fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8)
        with atomic_write(out_dir / "similarity.png") as fh:
            fig.savefig(fh, format="png", dpi=120, bbox_inches="tight")
        plt.close(fig)
        written.append(out_dir / "similarity.png")

    if "attention" in data:
        fig = attention_figure(np.asarray(data["attention"]), tasks)
        with atomic_write(out_dir / "attention.png") as fh:
            fig.savefig(fh, format="png", dpi=120, bbox_inches="tight")
        plt.close(fig)
        written.append(out_dir / "attention.png")
    return written


def attention_image(attention: np.ndarray, tasks: Sequence[str], title: str) -> np.ndarray:
    """:func:`attention_figure` drawn to an ``(H, W, 3)`` uint8 RGB array (for TensorBoard and W&B)."""
    fig = attention_figure(attention, tasks, title)  # selects the Agg backend before pyplot is imported
    import matplotlib.pyplot as plt

    try:
        fig.tight_layout()  # room for the task labels (savefig's bbox_inches="tight" does this for files)
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    finally:
        plt.close(fig)


def attention_figure(
    attention: np.ndarray, tasks: Sequence[str], title: str = "attention over the k encoders"
):
    """The ``(n_tasks, k)`` attention heatmap as a matplotlib figure (``attention.png``, and the image the
    run logger sends to TensorBoard and W&B at each evaluation)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(0.7 * attention.shape[1] + 3, 0.35 * len(tasks) + 1.5))
    im = _heatmap(
        ax, attention, tasks, [f"enc {j}" for j in range(attention.shape[1])], title, vmin=0, vmax=1
    )
    fig.colorbar(im, ax=ax)
    return fig


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m agents.interpret", description="Attention and similarity figures from a checkpoint."
    )
    parser.add_argument("run", help="a run folder or a checkpoint file written by agents.train")
    parser.add_argument("--out", help="where to write the figures (default: the run folder)")
    args = parser.parse_args(argv)

    try:
        agent, state = load_agent(args.run)
    except (CheckpointError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    train = json.loads(state["config"]["train"])
    suite = train_suite(train["env_id"], train.get("task"))
    buf = to_numpy(state["buffer"])
    out = Path(args.out) if args.out else checkpoint_path(args.run).parent
    states = buffer_states(buf["state"], buf["size"])
    for path in write_figures(agent, suite, out, states=states, context=train):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
