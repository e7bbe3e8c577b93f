"""The run logs people look at: per-task success and CARE's attention in TensorBoard, and the opt-in
Weights & Biases run in offline mode, read back from what they wrote in the run folder."""

from __future__ import annotations

import csv
import json
import struct
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from wandb.proto import wandb_internal_pb2

import bcmdp
from agents.run_log import RunLogger, WandbRun
from agents.train import main, parse
from tests.agents.conftest import TINY_CARE

TASKS = bcmdp.get_suite("Toy").tasks
EVAL_STEPS = [0, 50, 100]


def wandb_records(run_dir: Path) -> list:
    """Every record of the one offline W&B run under ``run_dir/wandb``, parsed from its ``.wandb`` file:
    LevelDB-log blocks of 32 KiB after a 7-byte ``:W&B`` header, each chunk ``crc32 (type + data), length,
    type`` (1 full, 2 first, 3 middle, 4 last), each record a ``wandb_internal_pb2.Record``."""
    (path,) = (run_dir / "wandb").glob("offline-run-*/run-*.wandb")
    data = path.read_bytes()
    assert data[:4] == b":W&B"
    block, head = 32768, 7
    pos, pending, out = head, b"", []
    while pos + head <= len(data):
        if block - pos % block < head:  # a block's tail too short for a chunk header is padding
            pos += block - pos % block
            continue
        crc, length, kind = struct.unpack("<IHB", data[pos : pos + head])
        if kind == 0:
            break
        chunk = data[pos + head : pos + head + length]
        assert zlib.crc32(bytes([kind]) + chunk) == crc, f"corrupt chunk at byte {pos}"
        pos += head + length
        pending = chunk if kind in (1, 2) else pending + chunk
        if kind in (1, 4):
            record = wandb_internal_pb2.Record()
            record.ParseFromString(pending)
            out.append(record)
    return out


def wandb_history(run_dir: Path) -> list[dict]:
    """The logged rows (``wandb.log`` calls) of the offline run, values decoded from JSON."""
    rows = []
    for record in wandb_records(run_dir):
        if record.WhichOneof("record_type") == "history":
            rows.append(
                {"/".join(i.nested_key) or i.key: json.loads(i.value_json) for i in record.history.item}
            )
    return rows


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A short CARE run on the toy with TensorBoard and an offline W&B run."""
    run = tmp_path_factory.mktemp("logs") / "run"
    argv = ["--env-id", "bcmdp/Toy-v0", "--agent", "care-toy", "--steps-per-task", "100"]
    argv += ["--eval-every", "50", "--eval-episodes", "1", "--run-dir", str(run), "--no-progress"]
    argv += ["--no-interpret", "--wandb", "offline", "--wandb-project", "bcmdp-tests", *TINY_CARE]
    assert main(argv) == 0
    return run


def _eval_rows(run: Path) -> list[dict]:
    with (run / "eval.csv").open(newline="") as fh:
        return list(csv.DictReader(fh))


def test_tensorboard_has_per_task_success_and_attention_at_each_evaluation(run):
    events = EventAccumulator(str(run / "tb"), size_guidance={"scalars": 0, "images": 0})
    events.Reload()
    tags = set(events.Tags()["scalars"])
    evals = _eval_rows(run)
    for task in TASKS:
        series = events.Scalars(f"eval/success/{task}")
        assert [e.step for e in series] == EVAL_STEPS
        assert [e.value for e in series] == [float(r[f"all/success/{task}"]) for r in evals]
    weights = np.array(
        [[[e.value for e in events.Scalars(f"attention/{t}/enc{j}")] for j in range(3)] for t in TASKS]
    )  # (task, encoder, evaluation)
    assert weights.shape == (len(TASKS), 3, len(EVAL_STEPS))
    assert {f"attention/{t}/enc3" for t in TASKS}.isdisjoint(tags)  # k = 3 encoders, no more
    np.testing.assert_allclose(weights.sum(1), 1.0, rtol=1e-5)  # each task's weights sum to 1
    assert not np.allclose(weights[..., -1], weights[..., 0])  # training moved them

    images = events.Images("attention")
    assert [i.step for i in images] == EVAL_STEPS
    assert images[0].encoded_image_string[:8] == b"\x89PNG\r\n\x1a\n"
    assert images[0].width > 200 and images[0].height > 200


def test_offline_wandb_run_holds_the_same_scalars_images_and_config(run):
    history = wandb_history(run)
    evals = _eval_rows(run)
    success = [r for r in history if "eval/success" in r]
    assert [r["env_step"] for r in success] == EVAL_STEPS
    for row, csv_row in zip(success, evals, strict=True):
        # the CSV holds 6 significant digits
        assert row["eval/success"] == pytest.approx(float(csv_row["all/success"]), rel=1e-5)
        for task in TASKS:
            assert row[f"eval/success/{task}"] == float(csv_row[f"all/success/{task}"])  # 0 or 1
    train = [r for r in history if "train/critic_loss" in r]
    assert [r["env_step"] for r in train] == [50, 100]  # one row per 50-step episode
    attention = [r for r in history if "attention/reach-red/enc0" in r]
    assert [r["env_step"] for r in attention] == EVAL_STEPS
    sums = [sum(r[f"attention/{t}/enc{j}"] for j in range(3)) for r in attention for t in TASKS]
    np.testing.assert_allclose(sums, 1.0, rtol=1e-5)

    images = [r for r in history if r.get("attention/_type") == "image-file"]
    assert [r["env_step"] for r in images] == EVAL_STEPS
    files = run / "wandb" / "latest-run" / "files"
    for r in images:
        png = files / r["attention/path"]
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and r["attention/width"] > 200

    (config,) = [r.config for r in wandb_records(run) if r.WhichOneof("record_type") == "config"]
    values = {i.key: json.loads(i.value_json) for i in config.update}
    assert values["train"]["env_id"] == "bcmdp/Toy-v0" and values["preset"] == "care-toy"
    assert values["agent"]["n_experts"] == 3
    (run_record,) = [r.run for r in wandb_records(run) if r.WhichOneof("record_type") == "run"]
    assert run_record.project == "bcmdp-tests" and run_record.display_name == "run"


def test_wandb_flag_choices_and_a_clear_error_without_the_package(tmp_path, monkeypatch, capsys):
    assert parse([]).config.wandb == "off"
    with pytest.raises(SystemExit):
        parse(["--wandb", "ofline"])
    assert "offline" in capsys.readouterr().err  # tyro lists the choices
    with pytest.raises(ValueError, match="off.*offline.*online"):
        RunLogger(tmp_path, tensorboard=False, wandb="ofline")
    monkeypatch.setitem(sys.modules, "wandb", None)  # as if wandb were not installed
    with pytest.raises(ImportError, match=r"bcmdp\[wandb\]"):
        WandbRun(tmp_path, "offline", "bcmdp")
