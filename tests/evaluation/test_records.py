"""bcmdp.evaluation.records: result records, their schema, files and training curves."""

from __future__ import annotations

import json
import os

import pytest

import bcmdp
from bcmdp.envs.toy import oracle_action
from bcmdp.evaluation import (
    ResultFileError,
    evaluate,
    load_result,
    save_result,
    training_record,
    validate_record,
)
from bcmdp.evaluation.records import SCHEMA_FILE

TOY_ZS_TEST = ("reach-yellow", "halfway-blue", "mirror-green")


def test_record_round_trip_and_schema(tmp_path) -> None:
    result = evaluate("oracle", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=4, seed=1)
    path = result.save(tmp_path / "sub" / "r.json")
    back = load_result(path)
    assert back == json.loads(json.dumps(result))
    for key in ("bcmdp", "metaworld", "mujoco", "gymnasium"):
        assert key in back["versions"]
    assert back["versions"]["bcmdp"] == bcmdp.__version__
    assert back["embedding_model"]["dim"] == 384
    schema = json.loads(SCHEMA_FILE.read_text())
    assert set(schema["required"]) <= set(back)
    task_required = set(schema["$defs"]["task"]["required"])
    assert task_required <= set(back["tasks"][0])
    assert set(schema["$defs"]["protocol"]["required"]) <= set(back["protocol"])
    assert schema["properties"]["schema_version"]["const"] == back["schema_version"]


def test_unreadable_or_foreign_result_files(tmp_path) -> None:
    (tmp_path / "text.json").write_text("{not json")
    (tmp_path / "other.json").write_text(json.dumps({"model": "x"}))
    good = evaluate("zeros", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=1)
    future = dict(good, schema_version=99)
    (tmp_path / "future.json").write_text(json.dumps(future))
    broken = json.loads(json.dumps(good))
    broken["tasks"][0]["successes"] = [1, 0, 1]
    (tmp_path / "broken.json").write_text(json.dumps(broken))
    cases = {
        "missing.json": "no such result file",
        "text.json": "not JSON",
        "other.json": "not a bcmdp result record",
        "future.json": "schema version 99",
        "broken.json": r"\['successes'\] has 3 entries for 1 episodes",
    }
    for name, message in cases.items():
        with pytest.raises(ResultFileError, match=message) as err:
            load_result(tmp_path / name)
        assert "\n" not in str(err.value) and name in str(err.value)


def test_interrupted_write_leaves_the_old_file(tmp_path, monkeypatch) -> None:
    result = evaluate("zeros", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=1)
    path = tmp_path / "r.json"
    path.write_text("previous")

    def boom(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        save_result(result, path)
    monkeypatch.undo()
    assert path.read_text() == "previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]  # no temp file left behind
    save_result(result, path)
    assert load_result(path)["env_id"] == "bcmdp/Toy-ZS-v0"


def test_training_record_holds_the_curve_and_the_final_figures() -> None:
    evals = []
    for steps, scale in ((100, 0.0), (200, 1.0), (300, 0.3)):

        def pol(obs, scale=scale):
            return scale * oracle_action(obs)

        evals.append((steps, evaluate(pol, "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=4)))
    record = training_record(evals)
    validate_record(record)
    series = record["time_series"]
    assert series["steps_per_task"] == [100, 200, 300]
    assert series["success"] == [e[1].success for e in evals]
    assert series["success"][1] == 1.0 and series["success"][0] == 0.0
    assert record["overall"] == evals[-1][1]["overall"]  # "final" is the last evaluation
    assert set(series["task_success"]) == set(TOY_ZS_TEST)
    with pytest.raises(ValueError, match="strictly increasing"):
        training_record([(100, evals[0][1]), (100, evals[1][1])])
