"""Run logs: CSV files, TensorBoard and (opt-in) Weights & Biases in the run folder, and the
hyperparameter table.

A run folder holds ``train.csv`` (one row per training episode: steps, success, returns, losses,
throughput), ``eval.csv`` (one row per evaluation and split), ``hparams.md`` (the table printed at
start), ``tb/`` (TensorBoard event files, when ``tensorboard`` is installed) and, with ``wandb`` set to
``offline`` or ``online``, ``wandb/`` (the W&B run; ``wandb sync`` uploads an offline one later). CSV
rows are plain numbers, so ``pandas.read_csv`` or the ``csv`` module read them back. TensorBoard and
W&B get the same scalars under the same tags, with the env step per task as their x axis, and at each
evaluation of a CARE agent the attention weights (a scalar per task and encoder, and a heatmap image).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import time
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from agents.common.config import field_docs
from agents.interpret import attention_image
from bcmdp.io import NO_ROOM, atomic_write, write_error

WANDB_MODES = ("off", "offline", "online")
"""``off``: no W&B; ``offline``: a local W&B run under ``run_dir/wandb`` (no network, no account);
``online``: stream to the W&B server (needs ``wandb login``)."""


def hparam_rows(sections: Mapping[str, Any]) -> list[tuple[str, str, str, str]]:
    """``(section, field, value, doc)`` for every field of each frozen config dataclass in ``sections``."""
    rows = []
    for section, config in sections.items():
        docs = field_docs(type(config))
        for f in dataclasses.fields(config):
            value = getattr(config, f.name)
            rows.append(
                (section, f.name, repr(value) if isinstance(value, str) else str(value), docs.get(f.name, ""))
            )
    return rows


def hparam_table(sections: Mapping[str, Any], docs: bool = True) -> str:
    """The hyperparameters as a Markdown table (what ``agents.train`` prints and logs at start)."""
    rows = hparam_rows(sections)
    head = "| section | hyperparameter | value |" + (" meaning |" if docs else "")
    rule = "|---|---|---|" + ("---|" if docs else "")
    lines = [head, rule]
    for section, name, value, doc in rows:
        cell = doc.replace("|", "\\|")
        lines.append(f"| {section} | `{name}` | {value} |" + (f" {cell} |" if docs else ""))
    return "\n".join(lines)


class CSVLog:
    """An append-only CSV file whose header grows when a row brings a new column (the file is rewritten
    once then, atomically). Reopening an existing file continues it.

    A log is only a record of the run, the checkpoint is the run, so a damaged log never stops a resume:
    a partial last line (a kill mid-append) and rows that do not parse (a wrong number of cells, or a
    first column, the step, that is not a number) are dropped with a warning, and a file that cannot be
    read at all is kept aside as ``<name>.corrupt-<time>`` and started afresh.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.columns: list[str] = []
        self.rows: list[dict[str, str]] = []
        if self.path.exists():
            self._read()

    def _read(self) -> None:
        try:
            text = self.path.read_text(encoding="utf-8")
            lines = text.splitlines(keepends=True)
            partial = bool(lines) and not lines[-1].endswith("\n")
            if partial:  # the last append was cut off mid-line
                lines = lines[:-1]
            reader = csv.reader(io.StringIO("".join(lines)))
            header = next(reader, [])
            if not header or len(set(header)) != len(header) or any(not c for c in header):
                raise ValueError(f"no usable header ({header[:4]!r})")
            rows, dropped = [], int(partial)
            for cells in reader:
                if len(cells) != len(header) or not _number(cells[0]):
                    dropped += 1
                    continue
                rows.append(dict(zip(header, cells)))
        except (OSError, UnicodeDecodeError, ValueError, csv.Error) as err:
            aside = self.path.with_name(f"{self.path.name}.corrupt-{time.strftime('%Y%m%d-%H%M%S')}")
            self.path.replace(aside)
            warnings.warn(
                f"{self.path} could not be read ({err}); kept it as {aside.name}, starting afresh",
                stacklevel=3,
            )
            return
        self.columns, self.rows = header, rows
        if dropped:
            warnings.warn(
                f"{self.path}: dropped {dropped} damaged row(s) (a kill mid-write leaves a partial line)",
                stacklevel=3,
            )
            self._rewrite()

    def write(self, row: Mapping[str, Any]) -> None:
        row = {k: _cell(v) for k, v in row.items()}
        new = [k for k in row if k not in self.columns]
        self.rows.append(row)
        if new or not self.path.exists():
            self.columns += new
            self._rewrite()
        else:
            try:
                with self.path.open("a", newline="") as fh:
                    csv.DictWriter(fh, self.columns, lineterminator="\n").writerow(row)
            except OSError as err:
                if err.errno in NO_ROOM:
                    raise write_error(self.path, err) from err
                raise

    def truncate_after(self, column: str, value: float) -> int:
        """Drop rows whose ``column`` exceeds ``value`` (rows a killed run wrote after its last
        checkpoint, which the resumed run writes again); returns how many were dropped."""
        keep = [r for r in self.rows if not _number(r.get(column, "")) or float(r[column]) <= value]
        dropped = len(self.rows) - len(keep)
        if dropped:
            self.rows = keep
            self._rewrite()
        return dropped

    def _rewrite(self) -> None:
        with atomic_write(self.path, "w") as fh:
            writer = csv.DictWriter(fh, self.columns, lineterminator="\n")
            writer.writeheader()
            writer.writerows(self.rows)


def _number(text: Any) -> bool:
    try:
        float(text)
    except (TypeError, ValueError):
        return False
    return True


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return str(value)


class RunLogger:
    """CSV files (one per stream) plus TensorBoard scalars under ``run_dir`` and, opt-in, a W&B run.

    ``log("train", step, {...})`` appends a row to ``train.csv`` and writes each number as the scalar
    ``train/<name>`` at ``step`` (env steps per task) to TensorBoard and W&B; :meth:`scalars` writes
    scalars only; :meth:`attention` the attention weights of an evaluation.
    """

    def __init__(
        self,
        run_dir: str | Path,
        tensorboard: bool = True,
        purge_step: int | None = None,
        wandb: str = "off",
        wandb_project: str = "bcmdp",
        quiet: bool = False,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._csv: dict[str, CSVLog] = {}
        self.writer = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard is an optional extra
                warnings.warn("tensorboard is not installed; logging to CSV only", stacklevel=2)
            else:
                # purge_step: a resumed run drops the events a killed run wrote after its checkpoint
                self.writer = SummaryWriter(str(self.run_dir / "tb"), purge_step=purge_step)
        self.wandb = (
            None if wandb == "off" else WandbRun(self.run_dir, wandb, wandb_project, purge_step, quiet)
        )
        self._images = True

    def csv(self, stream: str) -> CSVLog:
        if stream not in self._csv:
            self._csv[stream] = CSVLog(self.run_dir / f"{stream}.csv")
        return self._csv[stream]

    def log(self, stream: str, step: int, metrics: Mapping[str, Any], prefix: str | None = None) -> None:
        self.csv(stream).write(metrics)
        self.scalars(prefix or stream, step, {k: v for k, v in metrics.items() if k != "step"})

    def scalars(self, prefix: str, step: int, metrics: Mapping[str, Any]) -> None:
        """Each number of ``metrics`` as the scalar ``<prefix>/<name>`` at ``step``."""
        numbers = {
            f"{prefix}/{k}": float(v)
            for k, v in metrics.items()
            if isinstance(v, int | float | np.number) and not isinstance(v, bool)
        }
        if self.writer is not None:
            for tag, value in numbers.items():
                self.writer.add_scalar(tag, value, step)
        if self.wandb is not None:
            self.wandb.log(step, numbers)

    def attention(self, step: int, tasks: Sequence[str], weights: np.ndarray) -> None:
        """The ``(n_tasks, k)`` attention weights at ``step``: the scalars ``attention/<task>/enc<j>`` and
        the heatmap image ``attention`` (the image needs matplotlib; without it, scalars only)."""
        weights = np.asarray(weights)
        self.scalars(
            "attention",
            step,
            {
                f"{task}/enc{j}": weights[i, j]
                for i, task in enumerate(tasks)
                for j in range(weights.shape[1])
            },
        )
        if not self._images or (self.writer is None and self.wandb is None):
            return
        try:
            image = attention_image(weights, tasks, f"attention over the k encoders, step {step:,}")
        except ImportError:
            warnings.warn("matplotlib is not installed; attention logged as scalars only", stacklevel=2)
            self._images = False
            return
        if self.writer is not None:
            self.writer.add_image("attention", image, step, dataformats="HWC")
        if self.wandb is not None:
            self.wandb.image(step, "attention", image)

    def config(self, payload: Mapping[str, Any]) -> None:
        """The run's configuration (``config.json``'s content) for W&B's run config."""
        if self.wandb is not None:
            self.wandb.config(payload)

    def text(self, tag: str, text: str, step: int = 0) -> None:
        if self.writer is not None:
            self.writer.add_text(tag, text, step)

    def truncate_after(self, step: int, streams: Iterable[str] = ("train", "eval")) -> None:
        for stream in streams:
            if (self.run_dir / f"{stream}.csv").exists():
                self.csv(stream).truncate_after("step", step)

    def flush(self) -> None:
        if self.writer is not None:
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        if self.wandb is not None:
            self.wandb.close()
            self.wandb = None


class WandbRun:
    """A Weights & Biases run under ``run_dir/wandb`` whose x axis is ``env_step`` (env steps per task).

    ``mode="offline"`` needs neither network nor account (``wandb sync run_dir/wandb/offline-run-*``
    uploads it later). A resumed run (``resumed_from``) starts a new W&B run in the same group, named
    after the run folder and the step it resumed at.
    """

    def __init__(
        self, run_dir: Path, mode: str, project: str, resumed_from: int | None = None, quiet: bool = False
    ) -> None:
        if mode not in WANDB_MODES[1:]:
            raise ValueError(f"wandb must be one of {WANDB_MODES}, got {mode!r}")
        try:
            import wandb
        except ImportError as err:
            raise ImportError(
                f"--wandb {mode} needs the wandb package: pip install 'bcmdp[wandb]' (or pip install wandb)"
            ) from err
        self._wandb = wandb
        name = run_dir.name if resumed_from is None else f"{run_dir.name}-resumed-{resumed_from}"
        self.run = wandb.init(
            mode=mode,
            dir=str(run_dir),
            project=project,
            name=name,
            group=run_dir.name,
            settings=wandb.Settings(console="off", silent=quiet),
        )
        self.run.define_metric("env_step")
        self.run.define_metric("*", step_metric="env_step")

    def log(self, step: int, values: Mapping[str, Any]) -> None:
        if values:
            self.run.log({"env_step": step, **values})

    def image(self, step: int, tag: str, image: np.ndarray) -> None:
        self.log(step, {tag: self._wandb.Image(image)})

    def config(self, payload: Mapping[str, Any]) -> None:
        self.run.config.update(dict(payload), allow_val_change=True)

    def close(self) -> None:
        self.run.finish()
