"""Run logs: CSV files and TensorBoard scalars in the run folder, and the hyperparameter table.

A run folder holds ``train.csv`` (one row per training episode: steps, success, returns, losses,
throughput), ``eval.csv`` (one row per evaluation and split), ``hparams.md`` (the table printed at
start) and ``tb/`` (TensorBoard event files, when ``tensorboard`` is installed). CSV rows are plain
numbers, so ``pandas.read_csv`` or the ``csv`` module read them back.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import time
import warnings
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from agents.common.config import field_docs
from bcmdp.io import atomic_write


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
            with self.path.open("a", newline="") as fh:
                csv.DictWriter(fh, self.columns, lineterminator="\n").writerow(row)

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
    """CSV files (one per stream) plus TensorBoard scalars under ``run_dir``.

    ``log("train", step, {...})`` appends a row to ``train.csv`` and writes each number as the
    TensorBoard scalar ``train/<name>`` at ``step`` (env steps per task).
    """

    def __init__(self, run_dir: str | Path, tensorboard: bool = True, purge_step: int | None = None) -> None:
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

    def csv(self, stream: str) -> CSVLog:
        if stream not in self._csv:
            self._csv[stream] = CSVLog(self.run_dir / f"{stream}.csv")
        return self._csv[stream]

    def log(self, stream: str, step: int, metrics: Mapping[str, Any], prefix: str | None = None) -> None:
        self.csv(stream).write(metrics)
        if self.writer is not None:
            tag = prefix or stream
            for key, value in metrics.items():
                if isinstance(value, int | float) and not isinstance(value, bool) and key != "step":
                    self.writer.add_scalar(f"{tag}/{key}", value, step)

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
