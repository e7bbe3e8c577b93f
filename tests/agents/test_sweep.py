"""agents.sweep on a real local Ray instance with tiny toy cells: the table, idempotent reruns, a stopped
sweep resuming to the uninterrupted result, a failing cell reported while the others finish, and bad
grids refused before anything starts."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import safetensors.torch
import torch

from agents.checkpoint import load_checkpoint
from agents.policy import RUN_LOADER
from agents.policy_file import POLICY_FILE, is_policy_file, policy_header
from agents.sweep import engine, report
from agents.sweep.cli import main
from agents.sweep.grid import (
    Grid,
    GridError,
    budget_name,
    expand,
    load_file,
    method_label,
    parse_budget,
    parse_seeds,
)
from agents.sweep.paper import (
    CARE,
    MT_SAC,
    MT_SAC_ONE_HOT,
    NOT_IN_PAPER,
    TABLES,
    paper_row,
    paper_table,
    system,
)
from agents.sweep.report import BETTER, WORSE, _marker, tables, write_sweep_report
from agents.sweep.results import adopt, export, find_runs, portable
from agents.sweep.state import FAILED, FINISHED, STOPPED, latest_step, read_state
from agents.trainer import Trainer
from bcmdp.evaluation import variation_schedule
from tests._runs import tiny_config

ray = pytest.importorskip("ray")

# small enough that a cell's training takes seconds; valid for both presets
TINY = ("hidden_dim=32", "hidden_layers=1", "batch_per_task=8", "init_steps=50", "buffer_capacity=4000")
TRAIN = {
    "eval_every": 100,
    "eval_episodes": 2,
    "checkpoint_every": 50,
    "interpret": False,
    "tensorboard": False,
    "goals": "resample",  # the env streams matter for the resume check
}
STEPS = 300


def tiny_grid(presets=("care-toy", "sac-toy"), seeds=(0, 1), **changes) -> Grid:
    fields = dict(
        presets=tuple(presets),
        seeds=tuple(seeds),
        env_ids=("bcmdp/Toy-v0",),
        steps_per_task=(STEPS,),
        train=dict(TRAIN),
        overrides=TINY,
        label=None,
    )
    fields.update(changes)
    return Grid(**fields)


def cli_args(root: Path, presets=("care-toy", "sac-toy"), seeds="0-1") -> list[str]:
    args = ["--root", str(root), "--presets", *presets, "--seeds", seeds, "--env-ids", "bcmdp/Toy-v0"]
    args += ["--steps-per-task", str(STEPS), "--no-progress"]
    args += [f"--train={k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in TRAIN.items()]
    return args + [f"--set={o}" for o in TINY]


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray instance (2 CPUs) for the module; run_plans joins it."""
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


def sweep(root: Path, grid: Grid, retry_failed: bool = False) -> engine.Outcome:
    plans = engine.plan_cells(expand([grid]), root, retry_failed=retry_failed)
    return engine.run_plans(plans, progress=False)


def curves(run_dir: Path) -> dict:
    record = json.loads((run_dir / "eval-all.json").read_text())
    return {"time_series": record["time_series"], "tasks": record["tasks"]}


def leaves(tree, prefix: str = "") -> dict[str, object]:
    """Every leaf of a nested state dict, by its path."""
    if isinstance(tree, dict):
        return {k: v for key, sub in tree.items() for k, v in leaves(sub, f"{prefix}/{key}").items()}
    if isinstance(tree, list | tuple):
        return {k: v for i, sub in enumerate(tree) for k, v in leaves(sub, f"{prefix}/{i}").items()}
    return {prefix: tree}


# -- grids ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--presets", "care-tyo"], "Did you mean 'care-toy'"),
        (["--env-ids", "bcmdp/Toy-v9"], "did you mean 'bcmdp/Toy-v0'"),
        (["--train", "eval_evry=5"], "did you mean 'eval_every'"),
        (["--set", "n_expert=2"], "Did you mean n_experts"),
        (["--set", "hidden_dim=wide"], "expected an integer"),
        (["--splits", "tset"], "did you mean 'test'"),
        (["--seeds", "3-1"], "is empty"),
        (["--steps-per-task", "1.5x"], "is not a number"),
        (["--train", "run_dir=x"], "set by the sweep"),
    ],
)
def test_bad_grid_fails_before_anything_starts(tmp_path, capsys, args, message):
    base = {"--presets": ["care-toy"], "--seeds": ["0"], "--env-ids": ["bcmdp/Toy-ZS-v0"]}
    base["--steps-per-task"] = ["100"]
    flag = args[0]
    if flag in base:
        base[flag] = args[1:]
        extra = []
    else:
        extra = args
    argv = ["--root", str(tmp_path / "root")] + [x for k, v in base.items() for x in (k, *v)] + extra
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "root").exists()


def test_empty_grid_and_missing_root_are_refused(tmp_path, capsys):
    assert main(["--root", str(tmp_path)]) == 2
    assert "the grid is empty: it has no presets, seeds, env_ids, steps_per_task" in capsys.readouterr().err
    assert (
        main(["--presets", "care-toy", "--seeds", "0", "--env-ids", "Toy-v0", "--steps-per-task", "9"]) == 2
    )
    assert "--root" in capsys.readouterr().err
    with pytest.raises(GridError, match="no presets"):
        expand([Grid(seeds=(0,), env_ids=("bcmdp/Toy-v0",), steps_per_task=(5,))])


def test_sweep_file_grids_inherit_the_top_level_and_cells_are_named_for_people(tmp_path):
    path = tmp_path / "sweep.toml"
    path.write_text(
        'root = "runs/x"\npresets = ["care", "sac-toy"]\nseeds = ["0-1", 4]\nsteps_per_task = ["2k"]\n'
        "set = { hidden_dim = 32 }\n"
        '[[grid]]\nenv_ids = ["bcmdp/Toy-v0"]\n'
        '[[grid]]\nenv_ids = ["Toy-ZS-v0"]\nsplits = ["train"]\nexperiments = ["paper"]\n'
        'train = { goals = "resample", eval_every = 500, device = "cpu" }\n'
    )
    grids, root = load_file(path)
    assert root == "runs/x" and len(grids) == 2
    cells = expand(grids)
    names = [c.name for c in cells]
    assert len(cells) == 2 * 2 * 3
    assert names[0] == "Toy-v0/care-toy+hidden_dim=32/bcmdp/2k/s0"  # "care" resolved for the toy suite
    assert "Toy-ZS-v0_train/sac-toy+hidden_dim=32/paper/2k/s4" in names
    zs = cells[-1]
    assert dict(zs.train) == {"eval_every": 500, "goals": "resample"}
    assert dict(zs.execution)["device"] == "cpu"  # how it runs, not what it measures: not in its identity
    argv = zs.train_argv("/r", threads=1)
    assert argv[argv.index("--goals") + 1] == "resample" and "--split" in argv and "num_threads=1" in argv

    path.write_text(
        'presets = ["care-toy"]\nseeds = [0]\nsteps_per_task = [100]\nenv_id = ["bcmdp/Toy-v0"]\n'
    )
    with pytest.raises(GridError, match="did you mean 'env_ids'"):
        load_file(path)
    one = {"presets": ("care-toy",), "seeds": (0,)}
    clash = [tiny_grid(**one), tiny_grid(**one, train={**TRAIN, "eval_every": 50})]
    with pytest.raises(GridError, match="share the folder .* give one of their grids a label"):
        expand(clash)
    labelled = expand([clash[0], Grid(**{**clash[1].__dict__, "label": "care-toy-fast"})])
    assert any(c.name.startswith("Toy-v0/care-toy-fast/") for c in labelled)


def test_budgets_and_seeds_parse():
    assert [parse_budget(b) for b in ("100k", "2M", 1500, "0.5M")] == [100_000, 2_000_000, 1500, 500_000]
    assert [budget_name(n) for n in (100_000, 2_000_000, 1500)] == ["100k", "2M", "1500"]
    assert parse_seeds(["0-2", "5,7", 1]) == (0, 1, 2, 5, 7)
    # exact, never through a float (which made this 99,999,999,999,999,991,433,150,857,216)
    assert parse_budget("99999999999999999999999M") == 99_999_999_999_999_999_999_999 * 10**6
    assert parse_budget("0.000001M") == 1 and budget_name(parse_budget("12345678901234567890k")).endswith("k")
    for bad in ("0", "-3", "1e3", "0.0000001M"):
        with pytest.raises(GridError):
            parse_budget(bad)


def test_paper_numbers_and_markers():
    table = paper_table("bcmdp/MT10-v0", "all", 100_000)
    assert table is not None and table.label == "table::mt10::care_100k"
    assert paper_row(table, "care-mtrl-mt10").system == CARE and paper_row(table, "care-mt10").mean == 0.36
    # the paper's multi-task SAC is the state-only network; the one-hot id is a row the paper lacks
    assert paper_row(table, "sac-notask-mt10") == table.row(MT_SAC) and table.row(MT_SAC).marked
    assert paper_row(table, "sac-mt10") is None and system("sac-mt10") == MT_SAC_ONE_HOT in NOT_IN_PAPER
    assert all(t.row(MT_SAC_ONE_HOT) is None for t in TABLES)
    assert paper_table("bcmdp/Toy-v0", "all", 100_000) is None
    assert paper_table("bcmdp/MT10-ZS-v0", "test", 2_000_000).row(CARE).mean == 0.3
    # the reference first: `*` when it is better, `°` when the row is, nothing when the test says neither
    assert _marker([0.1, 0.12, 0.11], [0.5, 0.52, 0.49])[0] == BETTER
    assert _marker([0.5, 0.52, 0.49], [0.1, 0.12, 0.11])[0] == WORSE
    assert _marker([0.1, 0.5, 0.3], [0.2, 0.4, 0.35])[0] == ""
    assert _marker([0.1], [0.2, 0.4]) == ("", None)


# -- sweeps on Ray ---------------------------------------------------------------------------------------


def test_two_methods_two_seeds_make_the_table_and_a_rerun_trains_nothing(local_ray, tmp_path, capsys):
    root = tmp_path / "sweep"
    outcome = sweep(root, tiny_grid())
    assert outcome.exit_code == 0, engine.summary(outcome)
    assert sorted(s["status"] for s in outcome.results.values()) == [FINISHED] * 4
    runs = find_runs(root)
    assert sorted((r.method, r.seed) for r in runs) == sorted(
        (c.method, c.seed) for c in expand([tiny_grid()])
    )
    assert all(r.finished and r.last_step == STEPS for r in runs)

    md = write_sweep_report([root], tmp_path / "report").read_text()
    care = next(c.method for c in expand([tiny_grid(presets=("care-toy",), seeds=(0,))]))
    sac = care.replace("care-toy", "sac-toy")
    row = {line.split(" | ")[0].lstrip("| "): line for line in md.splitlines() if line.startswith("| ")}
    assert f"{care} (ref)" in row and sac in row
    for name in (f"{care} (ref)", sac):
        assert row[name].split(" | ")[1] == "2"  # seeds
    finals = [r.records["all"]["overall"]["success_rate"] for r in runs if r.method == sac]
    assert f"{np.mean(finals):.2f} ± " in row[sac].split(" | ")[4]
    assert len(list((tmp_path / "report").glob("*.png"))) == 2

    # the same command again: every cell is finished, nothing is started
    before = {p: (p / "train.csv").stat().st_mtime_ns for p in (r.path for r in runs)}
    attempts = {p: read_state(p)["attempt"] for p in before}
    assert main(cli_args(root)) == 0
    out = capsys.readouterr().out
    assert "4 cells under" in out and "4 finished" in out and "start" not in out
    assert {p: (p / "train.csv").stat().st_mtime_ns for p in before} == before
    assert {p: read_state(p)["attempt"] for p in before} == attempts
    assert main([*cli_args(root), "--dry-run"]) == 0
    assert capsys.readouterr().out.count("skip (finished) at 300 steps per task") == 4

    # a folder of hand-started runs reads the same; adopting one makes it a finished cell
    plain = tmp_path / "plain" / "some-run"
    export(root, tmp_path / "exported")
    shutil.copytree(runs[0].path, plain)
    (plain / "cell.json").unlink()
    exported = tmp_path / "exported" / runs[0].path.relative_to(root)
    assert not (exported / "checkpoint.pt").exists()
    assert is_policy_file(exported / POLICY_FILE) and RUN_LOADER.claims(str(exported))  # its final policy
    assert [r.method for r in find_runs(tmp_path / "plain")] == [runs[0].method]
    assert len(find_runs(tmp_path / "exported")) == 4
    # the records name no folder of this machine: the run's own folder relative to the root, "python"
    for record in (tmp_path / "exported").rglob("*.json"):
        assert str(tmp_path) not in record.read_text() and sys.executable not in record.read_text(), record
    assert (
        json.loads((exported / "config.json").read_text())["train"]["run_dir"]
        == exported.relative_to(tmp_path / "exported").as_posix()
    )
    assert read_state(exported)["command"][0] == "python"
    assert (
        policy_header(exported / POLICY_FILE)["train"]["run_dir"]
        == exported.relative_to(tmp_path / "exported").as_posix()
    )
    # a hand-started run's wall time comes from its training log, never from its evaluations alone
    (hand,) = find_runs(tmp_path / "plain")
    seconds, exact = hand.wall_time()
    assert seconds is not None and seconds > 0 and not exact
    assert (tmp_path / "exported" / runs[0].path.relative_to(root) / "train.csv").is_file()
    (plain / "train.csv").unlink()
    assert find_runs(tmp_path / "plain")[0].wall_time() == (None, False)
    link = adopt(plain, tmp_path / "adopted")
    assert (
        link.is_symlink()
        and str(link.relative_to(tmp_path / "adopted")) == runs[0].path.relative_to(root).as_posix()
    )


def _policy_content(path: Path) -> tuple[dict, dict[str, list]]:
    """A policy file's header without its creation time, and its tensors as lists."""
    header = policy_header(path)
    assert header is not None
    header.pop("created")
    return header, {k: v.tolist() for k, v in safetensors.torch.load(path.read_bytes()).items()}


def _train_toy(run_dir: Path, seed: int) -> None:
    """A tiny care-toy run (100 steps per task, one evaluation at the end), trained in this process."""
    trainer = Trainer(tiny_config(run_dir, seed=seed), quiet=True)
    try:
        trainer.run()
    finally:
        trainer.close()


def test_policies_are_added_to_earlier_records_from_runs_that_reproduce_them(tmp_path, capsys):
    first, again, dest = tmp_path / "first", tmp_path / "again", tmp_path / "records"
    cell, other = Path("Toy-v0/care-toy/bcmdp/100/s0"), Path("Toy-v0/care-toy/bcmdp/100/s1")
    _train_toy(first / cell, 0)
    _train_toy(again / cell, 0)  # trained again, as a retrain of committed records is
    _train_toy(again / other, 1)  # a run with no record yet
    export(first, dest)
    exported_policy = _policy_content(dest / cell / POLICY_FILE)
    (dest / cell / POLICY_FILE).unlink()  # records exported before the export wrote policies

    # a run without records under DEST is the plain export's work: refused, and nothing is written
    assert main(["export", str(again), str(dest), "--policies-only"]) == 2
    assert "does not exist" in capsys.readouterr().err and not list(dest.rglob(POLICY_FILE))

    export(again, tmp_path / "new")
    shutil.copytree(tmp_path / "new" / other, dest / other, ignore=shutil.ignore_patterns(POLICY_FILE))
    records = {p: p.read_bytes() for p in dest.rglob("*") if p.is_file()}
    assert main(["export", str(again), str(dest), "--policies-only"]) == 0
    assert "2 policies under" in capsys.readouterr().out
    assert _policy_content(dest / cell / POLICY_FILE) == exported_policy  # the retrain gives the same policy
    assert {p: p.read_bytes() for p in records} == records  # the records are as they were
    policies = {dest / cell / POLICY_FILE, dest / other / POLICY_FILE}
    assert {p for p in dest.rglob("*") if p.is_file()} - set(records) == policies
    # run again (a stopped call, say): the same policies are left as they are
    written = {p: p.stat().st_mtime_ns for p in policies}
    assert main(["export", str(again), str(dest), "--policies-only"]) == 0
    assert {p: p.stat().st_mtime_ns for p in policies} == written
    capsys.readouterr()

    def refused(*words: str) -> None:
        before = {p: p.read_bytes() for p in dest.rglob("*") if p.is_file()}
        assert main(["export", str(again), str(dest), "--policies-only"]) == 2
        err = capsys.readouterr().err
        assert all(w in err for w in words), err
        assert {p: p.read_bytes() for p in dest.rglob("*") if p.is_file()} == before  # nothing written

    # another policy already there is not replaced
    shutil.copyfile(dest / other / POLICY_FILE, dest / cell / POLICY_FILE)
    refused("holds another policy", "delete it")
    for policy in policies:
        policy.unlink()
    # a record its run does not reproduce, or a training record its run did not write
    record = json.loads((dest / other / "eval-all.json").read_text())
    changed = json.loads(json.dumps(record))
    changed["tasks"][2]["success_rate"] += 0.5
    (dest / other / "eval-all.json").write_text(json.dumps(changed))
    refused("does not reproduce", "tasks[2].success_rate", "nothing was written")
    (dest / other / "eval-all.json").write_text(json.dumps(record))
    (dest / other / "eval-test.json").write_text(json.dumps(record))
    refused("eval-test.json is a training record", "did not write")
    (dest / other / "eval-test.json").unlink()
    # a run whose checkpoint cannot be read: one line, not a traceback
    (again / other / "checkpoint.pt").write_bytes(b"not a checkpoint")
    refused(str(again / other / "checkpoint.pt"), "not a readable checkpoint")


@pytest.mark.slow  # three sweeps of one cell, one of them a separate driver process (about 2 minutes)
def test_a_stopped_sweep_resumes_to_the_uninterrupted_result(local_ray, tmp_path):
    grid = tiny_grid(presets=("care-toy",), seeds=(0,))
    split = tmp_path / "split"
    driver = subprocess.Popen(
        [sys.executable, "-m", "agents.sweep", *cli_args(split, ("care-toy",), "0"), "--address", local_ray],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    cell_dir = split / expand([grid])[0].path
    deadline = time.monotonic() + 240
    while (latest_step(cell_dir) or 0) < 100 and driver.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    driver.send_signal(signal.SIGTERM)  # as a scheduler (or Ctrl-C) would stop the sweep
    out, _ = driver.communicate(timeout=240)
    assert driver.returncode == 128 + signal.SIGTERM, out
    state = read_state(cell_dir)
    assert state["status"] == STOPPED and state["exit_code"] == 143, out
    stopped_at = load_checkpoint(cell_dir)["counters"]["step"]
    assert 100 <= stopped_at < STEPS

    plans = engine.plan_cells(expand([grid]), split)
    assert plans[0].action == "resume" and plans[0].step == stopped_at
    assert sweep(split, grid).exit_code == 0
    assert read_state(cell_dir)["attempt"] == 2

    full = tmp_path / "full"
    assert sweep(full, grid).exit_code == 0
    full_dir = full / expand([grid])[0].path
    assert curves(cell_dir) == curves(full_dir)
    a, b = leaves(load_checkpoint(cell_dir)["agent"]), leaves(load_checkpoint(full_dir)["agent"])
    assert a.keys() == b.keys() and any(isinstance(v, torch.Tensor) for v in a.values())
    for key, value in a.items():  # networks, targets, temperatures, optimiser moments
        assert torch.equal(value, b[key]) if isinstance(value, torch.Tensor) else value == b[key], key


def test_a_failing_cell_is_reported_with_its_log_while_the_others_finish(local_ray, tmp_path, capsys):
    root = tmp_path / "sweep"
    grid = tiny_grid(presets=("care-toy", "sac-toy"), seeds=(0,))
    cells = expand([grid])
    broken = root / cells[1].path
    broken.mkdir(parents=True)
    # a run of this cell whose checkpoint was truncated (a disk that filled, a node that died mid-write)
    config = {"train": {"env_id": "bcmdp/Toy-v0", "seed": 0, "steps_per_task": STEPS, "split": None}}
    config["train"].update(experiment="bcmdp", agent_overrides=list(TINY), **TRAIN)
    config["preset"] = "sac-toy"
    (broken / "config.json").write_text(json.dumps(config))
    (broken / "checkpoint.pt").write_bytes(b"PK\x03\x04 truncated")
    plans = engine.plan_cells(cells, root)
    assert [p.action for p in plans] == ["start", "resume"] and "unreadable" in plans[1].note

    outcome = engine.run_plans(plans, progress=False)
    assert outcome.exit_code == 1
    assert outcome.status(plans[0]) == FINISHED and outcome.status(plans[1]) == FAILED
    text = engine.summary(outcome)
    assert f"FAILED {cells[1].name} (exit code 2" in text and "is not a readable checkpoint" in text
    assert "1 failed, 1 finished" in text

    assert main(cli_args(root, ("care-toy", "sac-toy"), "0") + ["--dry-run"]) == 0
    assert "skip (failed; --retry-failed reruns it) (exit code 2)" in capsys.readouterr().out
    assert main(cli_args(root, ("care-toy", "sac-toy"), "0")) == 1  # not rerun, still reported
    assert "FAILED" in capsys.readouterr().out and read_state(broken)["attempt"] == 1
    retried = engine.plan_cells(cells, root, retry_failed=True)
    assert [p.action for p in retried] == ["finished", "resume"]


def test_a_folder_holding_another_run_is_refused_before_anything_starts(tmp_path):
    grid = tiny_grid(presets=("care-toy",), seeds=(0,))
    cell = expand([grid])[0]
    other = tmp_path / cell.path
    other.mkdir(parents=True)
    config = {"preset": "care-toy", "train": {"env_id": "bcmdp/Toy-v0", "seed": 0, "steps_per_task": 999}}
    (other / "config.json").write_text(json.dumps(config))
    with pytest.raises(GridError, match="holds another run .* steps_per_task: the run has 999, the cell 300"):
        engine.plan_cells([cell], tmp_path)
    assert sorted(os.listdir(other)) == ["config.json"]


@pytest.mark.parametrize(
    "folder, min_runs, min_rows",
    [
        ("sweep-toy", 130, 3 * 14),  # 13 methods x 5 seeds x 2 envs; a header and 13 rows per table
        ("sweep-mt10", 10, 6),  # care-mt10, sac-mt10 (3 seeds), care-mtrl-mt10 (2), both with bcmdp context
    ],
)
def test_docs_results_show_the_committed_sweeps(tmp_path, folder, min_runs, min_rows):
    """docs/results.md's sweep tables are the report of the records committed under docs/results/."""
    root = Path(__file__).resolve().parents[2]
    records = root / "docs" / "results" / folder
    page = (root / "docs" / "results.md").read_text()
    runs = find_runs(records)
    assert len(runs) >= min_runs and all(r.finished for r in runs)
    md = write_sweep_report([records], tmp_path, plots=False).read_text()
    rows = [line for line in md.splitlines() if line.startswith("| ")]
    assert len(rows) >= min_rows
    if folder == "sweep-mt10":  # its section says where each table's runs trained, as the report does
        rows += [line for line in md.splitlines() if line.startswith("Where the runs trained")]
    missing = [line for line in rows if line not in page]
    assert not missing, (
        f"docs/results.md is not the report of docs/results/{folder}; rerun the report:\n"
        + "\n".join(missing)
    )


def test_runs_of_other_context_settings_get_tables_of_their_own():
    """Runs of one experiment whose context differs (the MT10 records with bcmdp's own text and model)
    are measured on other observations: never one table, and the titles say what differs."""
    records = Path(__file__).resolve().parents[2] / "docs" / "results" / "sweep-mt10"
    found = tables(find_runs(records))
    assert len(found) == 2 and len({t.slug for t in found}) == 2
    by_text = {t.comparison.env_settings["descriptions"]: t for t in found}
    # care-mtrl runs made before its switches
    former = "+squash_log_det=exact+actor_attention=shared+target_context=copy"
    bcmdp_context = ["care-mt10+bcmdp-context", f"care-mtrl-mt10+bcmdp-context{former}"]
    assert sorted(by_text["bcmdp"].runs) == bcmdp_context
    paper_context = ["care-mt10", f"care-mtrl-mt10{former}", "sac-mt10", "sac-notask-mt10"]
    assert sorted(by_text["mtrl"].runs) == paper_context
    assert by_text["bcmdp"].title.endswith(
        "experiment 'paper' (descriptions 'bcmdp', embedding_model 'all-MiniLM-L6-v2')"
    )


def test_a_run_copied_under_another_seed_is_refused(tmp_path, capsys):
    """A run folder copied and its seed edited (config and records) is the same episodes under a seed
    that draws other goals: refused, naming both records, instead of tabled as a second seed."""
    records = Path(__file__).resolve().parents[2] / "docs" / "results" / "sweep-toy"
    run = next(r for r in find_runs(records) if r.env_id == "bcmdp/Toy-v0")
    root = tmp_path / "runs"
    original = root / run.path.relative_to(records)
    shutil.copytree(run.path, original)
    copy = original.with_name(f"s{run.seed + 7}")
    shutil.copytree(original, copy)
    config = json.loads((copy / "config.json").read_text())
    config["train"]["seed"] += 7
    (copy / "config.json").write_text(json.dumps(config))
    for path in copy.glob("eval-*.json"):
        record = json.loads(path.read_text())
        record["seed"] += 7
        path.write_text(json.dumps(record))
    assert main(["report", str(root), "--out", str(tmp_path / "report"), "--no-plots"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("error: ") and "one is a copy of the other" in err
    assert str(original / "eval-all.json") in err and str(copy / "eval-all.json") in err


def _table_rows(md: str) -> dict[str, list[str]]:
    rows = [line.strip("|").split(" | ") for line in md.splitlines() if line.startswith("| ")]
    return {cells[0].strip(): [c.strip() for c in cells] for cells in rows[1:]}


def test_mt10_report_gives_both_cadences_and_the_right_paper_rows(tmp_path):
    """The committed MT10 records: the best over training at the paper's cadence (every 10,000 steps) and
    at the released loop's (every 30,000), from the same records, each marked as biased upward (3 seeds,
    not 10); ``sac-mt10`` set beside no paper row."""
    records = Path(__file__).resolve().parents[2] / "docs" / "results" / "sweep-mt10"
    md = write_sweep_report([records], tmp_path, plots=False).read_text()
    header = next(line for line in md.splitlines() if line.startswith("| method"))
    assert "best mean over training, every 10,000 steps (the paper's cadence) | at step" in header
    assert "best mean over training, every 30,000 steps (the released loop's) | at step" in header
    rows = _table_rows(md)
    care, sac = rows["care-mt10 (ref)"], rows["sac-mt10"]
    assert care[1] == "3" and care[2:6] == ["0.37 ± 0.033 †", "100,050", "0.27 ± 0.033 †", "90,000"]
    assert sac[1] == "3" and sac[2:6] == ["0.37 ± 0.067 †", "60,000", "0.37 ± 0.067 †", "60,000"]
    assert sac[-1] == "none: Multi-task SAC + one-hot id (not in the paper)"
    assert care[-1] == "0.36 ± 0.035 (CARE (SAC + Metadata + ME))"
    assert "† Best over training over fewer than 10 seeds: biased upward against the CARE paper's" in md
    # the final policies scored on new goals: the mean of the seeds' metaworld-protocol records, where any
    notask = rows["sac-notask-mt10"]
    assert header.split(" | ")[8] == "final policy on new goals (`metaworld`)"
    scores = [
        json.loads((p / "eval-new-goals.json").read_text())["overall"]["success_rate"]
        for p in sorted((records / "MT10-v0" / "sac-notask-mt10").glob("paper/100k/s*"))
    ]
    assert len(scores) == 2 and notask[8] == f"{np.mean(scores):.2f} ± {np.std(scores, ddof=1) / 2**0.5:.3f}"
    assert care[8] == sac[8] == "-" and "**On new goals**" in md
    # each row says where its runs trained: CPU (and its matmul extension) and precision, from the records
    assert (
        "Where the runs trained (the `runtimes` of their config.json): not recorded: care-mt10 s0, "
        "sac-mt10 s0; Intel(R) Xeon(R) Processor, AMX, bf16 autocast: care-mt10 s1 s2, " in md
    )


def test_care_mtrl_runs_from_before_its_switches_are_not_pooled_with_new_ones(tmp_path):
    """The committed care-mtrl-mt10 records ran before the preset took the released code's actor
    attention, target context and log-density correction (their config.json lacks those fields): a run
    of today's preset is reported apart from them, never as one more seed."""
    records = Path(__file__).resolve().parents[2] / "docs" / "results" / "sweep-mt10" / "MT10-v0"
    old = records / "care-mtrl-mt10" / "paper" / "100k"
    root = tmp_path / "runs"
    for seed in ("s0", "s1"):
        shutil.copytree(old / seed, root / "MT10-v0" / "care-mtrl-mt10" / "paper" / "100k" / seed)
    new = root / "MT10-v0" / "care-mtrl-mt10" / "paper" / "100k" / "s2"
    shutil.copytree(old / "s0", new)
    config = json.loads((new / "config.json").read_text())
    config["train"]["seed"] = 2
    # as a new run writes it
    config["agent"].update(actor_attention="untrained", target_context="online", squash_log_det="floored")
    (new / "config.json").write_text(json.dumps(config))
    record = json.loads((new / "eval-all.json").read_text())
    record["seed"] = 2
    p = record["protocol"]
    drawn = variation_schedule([t["task_id"] for t in record["tasks"]], p["episodes_per_task"], 2, p["goals"])
    for task, variations in zip(record["tasks"], drawn.tolist()):
        task["variations"] = variations  # the goals seed 2 draws, so not a copy of seed 0's record
    (new / "eval-all.json").write_text(json.dumps(record))
    runs = {r.seed: r.method for r in find_runs(root)}
    former = "care-mtrl-mt10+squash_log_det=exact+actor_attention=shared+target_context=copy"
    assert runs == {0: former, 1: former, 2: "care-mtrl-mt10"}
    rows = _table_rows(write_sweep_report([root], tmp_path / "report", plots=False).read_text())
    assert rows[former][1] == "2" and rows["care-mtrl-mt10 (ref)"][1] == "1"


def test_runs_short_of_their_budget_are_listed_not_tabled_unless_asked(tmp_path):
    records = Path(__file__).resolve().parents[2] / "docs" / "results" / "sweep-toy"
    run = find_runs(records)[0]
    copy = tmp_path / "runs" / "longer"
    shutil.copytree(run.path, copy)
    config = json.loads((copy / "config.json").read_text())
    config["train"]["steps_per_task"] *= 2  # the same curve, now half of its budget
    (copy / "config.json").write_text(json.dumps(config))
    (copy / "cell.json").unlink()
    with pytest.raises(ValueError, match="none of the 1 runs has reached its budget"):
        write_sweep_report([tmp_path / "runs"], tmp_path / "out", plots=False)
    md = write_sweep_report([tmp_path / "runs", records], tmp_path / "out", plots=False).read_text()
    assert "## Runs not reported (short of their budget)" in md and str(copy) in md
    md = write_sweep_report([tmp_path / "runs"], tmp_path / "out", include_unfinished=True, plots=False)
    assert f"Unfinished (included as asked): {run.method} s{run.seed} at " in md.read_text()


def test_a_run_that_left_its_experiment_is_adopted_only_into_its_labelled_cell(tmp_path, capsys):
    """A hand-started run with a field set away from its experiment (here the context's centring) is not
    that experiment's own cell: adopting it without the sweep file is refused, with the file it goes to
    its labelled cell, and reports name it by that label, never as a seed of the plain method."""
    from agents.sweep.results import ResultsError
    from agents.sweep.state import mismatches
    from agents.train import main as train_main

    run = tmp_path / "by-hand" / "centred"
    argv = ["--agent", "care-toy", "--env-id", "bcmdp/Toy-v0", "--steps-per-task", "100", "--seed", "0"]
    argv += ["--embedding-transform", "center", "--eval-every", "100", "--eval-episodes", "1"]
    argv += ["--no-interpret", "--no-tensorboard", "--no-progress", "--run-dir", str(run)]
    assert train_main([*argv, *[a for o in TINY for a in ("--set", o)]]) == 0
    config = json.loads((run / "config.json").read_text())
    # the toy takes no reward_version: its None is not a deviation
    assert config["deviations"] == {
        "embedding_transform": ["none", "center"],
        "eval_every": [10000, 100],
        "eval_episodes": [5, 1],
    }

    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(
        'presets = ["care-toy"]\nseeds = [0]\nenv_ids = ["bcmdp/Toy-v0"]\nsteps_per_task = [100]\n'
        f"set = {{ {', '.join(o.replace('=', ' = ') for o in TINY)} }}\n"
        "train = { eval_every = 100, eval_episodes = 1 }\n"
        "[[grid]]\n"
        "[[grid]]\n"
        'label = "care-toy+centred"\ntrain = { embedding_transform = "center" }\n'
    )
    plain, centred = expand(load_file(sweep_file)[0])
    assert "embedding_transform: the run has 'center', the cell the experiment's 'none'" in mismatches(
        plain, config
    )
    assert mismatches(centred, config) == []

    root = tmp_path / "sweep"
    with pytest.raises(
        ResultsError, match="not the 'bcmdp' experiment's own cell: its rewards or context .*--config"
    ):
        adopt(run, root)
    assert not root.exists()
    assert main(["adopt", str(run), "--root", str(root)]) == 2
    assert "--config SWEEP_FILE" in capsys.readouterr().err
    assert main(["adopt", str(run), "--root", str(root), "--config", str(sweep_file)]) == 0
    link = root / centred.path
    assert link.is_symlink() and link.resolve() == run.resolve()
    assert not (root / plain.path).exists()
    assert [r.method for r in find_runs(root)] == ["care-toy+centred"]
    export(root, tmp_path / "exported")
    assert [r.method for r in find_runs(tmp_path / "exported")] == ["care-toy+centred"]
    exported = json.loads((tmp_path / "exported" / centred.path / "config.json").read_text())
    assert (
        exported["train"]["run_dir"] == centred.path.as_posix()
    )  # the adopted folder, as the sweep files it
    # read where it was made, outside any sweep's layout, it still says what it changed
    plain_name = method_label("care-toy", TINY)  # the preset and a digest of its changes
    assert [r.method for r in find_runs(tmp_path / "by-hand")] == [
        f"{plain_name}+embedding_transform=center"  # its context; its evaluation cadence is not named
    ]


def test_the_report_says_where_a_run_trained_and_where_it_moved():
    zen = {"from_step": 0, "precision": "fp32", "cpu": "AMD EPYC", "cpu_features": ["avx2", "fma"]}
    xeon = {
        "precision": "bf16 autocast",
        "cpu": "Intel Xeon",
        "cpu_features": ["avx2", "avx512f", "amx_tile"],
    }
    ident = {"cpu_id": "AuthenticAMD family 25 model 1"}

    def where(*stretches):
        return report._trained_on(SimpleNamespace(config={"runtimes": list(stretches)}))

    # a resume on the same kind of machine whose newer code records the family is one machine, not two
    assert (
        where(zen, {**zen, **ident, "from_step": 37050})
        == "AMD EPYC (AuthenticAMD family 25 model 1), AVX2, fp32"
    )
    assert where(zen, {**xeon, "from_step": 9000}, {**zen, "from_step": 12000}) == (
        "AMD EPYC, AVX2, fp32 then Intel Xeon, AMX, bf16 autocast from step 9,000 then AMD EPYC, AVX2, fp32 "
        "from step 12,000"
    )
    assert (
        where({**xeon, "from_step": 500}) == "not recorded, then Intel Xeon, AMX, bf16 autocast from step 500"
    )
    assert where() == "not recorded"


def test_portable_replaces_whole_paths_only():
    paths = {"/m/runs/a": "MT10-v0/x/s0", "/m/bin/py": "python", "/m/runs": "."}
    record = {
        "run_dir": "/m/runs/a",
        "log": "saved /m/runs/a/checkpoint.pt; /m/runs/ab kept; /m/runs/a.bak kept; ended in /m/runs/a.",
        "cmd": ["/m/bin/py", "--run-dir", "/m/runs"],
        "others": [
            "/mnt/m/runs/a/x",
            "/m/bin/py3",
            "PosixPath('/m/runs/a')",
            "/m/runs/b/x",
            "/m/runs/a\u00e9",
        ],
    }
    out = json.loads(portable(json.dumps(record), paths))
    assert out["run_dir"] == "MT10-v0/x/s0" and out["cmd"] == ["python", "--run-dir", "."]
    assert out["log"] == "saved MT10-v0/x/s0/checkpoint.pt; ./ab kept; ./a.bak kept; ended in MT10-v0/x/s0."
    assert out["others"] == [
        "/mnt/m/runs/a/x",
        "/m/bin/py3",
        "PosixPath('MT10-v0/x/s0')",
        "./b/x",
        "./a\u00e9",
    ]
    nested = json.dumps({"log_tail": json.dumps({"run_dir": "/m/runs/a"})})  # a JSON printout in the log
    assert json.loads(json.loads(portable(nested, paths))["log_tail"]) == {"run_dir": "MT10-v0/x/s0"}
    assert portable("{}", {"": "python"}) == "{}"  # an interpreter path Python could not find


def test_batch_seeds_trains_a_cells_seeds_in_one_process_with_the_same_records(local_ray, tmp_path):
    grid = tiny_grid(presets=("sac-toy",), seeds=(0, 1))
    plans = engine.plan_cells(expand([grid]), tmp_path / "batched")
    outcome = engine.run_plans(plans, progress=False, batch_seeds=True)
    assert outcome.exit_code == 0, engine.summary(outcome)
    states = [read_state(p.run_dir) for p in plans]
    assert [s["status"] for s in states] == [FINISHED, FINISHED]
    assert states[0]["pid"] == states[1]["pid"] and len(states[0]["batched_with"]) == 2
    assert (
        "--seeds" in states[0]["command"]
        and "training 2 seeds [0, 1]" in (plans[0].run_dir / "cell.log").read_text()
    )
    runs = find_runs(tmp_path / "batched")
    assert sorted(r.seed for r in runs) == [0, 1] and all(r.finished and r.last_step == STEPS for r in runs)
    # the same cells one process each: the same evaluation records (success counts are exact, see test_seeds)
    alone = sweep(tmp_path / "alone", grid)
    assert alone.exit_code == 0
    for p in plans:
        twin = tmp_path / "alone" / p.run_dir.relative_to(tmp_path / "batched")
        assert _successes(p.run_dir) == _successes(twin)
    # a rerun with --batch-seeds finds both finished and starts nothing
    again = engine.plan_cells(expand([grid]), tmp_path / "batched")
    assert [p.action for p in again] == ["finished", "finished"]


def test_batch_seeds_runs_a_method_that_cannot_batch_one_seed_per_process(local_ray, tmp_path, capsys):
    """sac-single's seeds cannot share a batch without stratified batches: with --batch-seeds its cells
    run one per process (the plan says so), while another method's seeds still form a group."""
    root = tmp_path / "mixed"
    uniform = "--set=batch_sampling=uniform"
    presets = ("sac-single-toy", "sac-toy")
    assert main([*cli_args(root, presets=presets), uniform, "--batch-seeds", "--dry-run"]) == 0
    out = capsys.readouterr().out
    batched = r"^--batch-seeds batched: seeds 0,1 of Toy-v0/sac-toy\S*/bcmdp/300 in one process$"
    assert re.search(batched, out, re.M)
    assert re.search(
        r"^--batch-seeds one per process: seeds 0,1 of Toy-v0/sac-single-toy\S*/bcmdp/300, since "
        r"sac-single with --seeds needs batch_sampling=per_task",
        out,
        re.M,
    )
    assert main([*cli_args(root, presets=("sac-single-toy",)), uniform, "--batch-seeds"]) == 0
    (folder,) = root.glob("Toy-v0/sac-single-toy*/bcmdp/300")
    states = [read_state(folder / f"s{s}") for s in (0, 1)]
    assert [s["status"] for s in states] == [FINISHED, FINISHED]
    assert states[0]["pid"] != states[1]["pid"] and not any("batched_with" in s for s in states)
    assert all("--seeds" not in s["command"] for s in states)


def _successes(run_dir: Path) -> list[tuple[str, int]]:
    return [(t["task"], t["successes"]) for t in json.loads((run_dir / "eval-all.json").read_text())["tasks"]]


def test_the_sweep_shows_which_cells_are_evaluating_and_how_far(tmp_path):
    """A cell's bar of env steps stands still while its trainer evaluates; the sweep's status line
    names the cell, the split and the episodes done, read from the trainer's own progress file."""
    from agents.trainer import Trainer
    from tests._runs import tiny_config

    (cell,) = expand([tiny_grid(presets=("care-toy",), seeds=(0,))])
    p = engine.plan_cells([cell], tmp_path)[0]
    trainer = Trainer(tiny_config(p.run_dir), quiet=True)
    assert engine.evaluating([p]) == []
    trainer._evaluation_progress("all")(0, None)
    assert engine.evaluating([p]) == [f"{cell.name}: evaluating all 0/?"]
    trainer._evaluation_progress("all")(12, 24)
    assert engine.evaluating([p]) == [f"{cell.name}: evaluating all 12/24"]
    trainer.run()  # its evaluations end with the file saying it is not evaluating
    trainer.close()
    assert engine.evaluating([p]) == []


def test_help_lists_every_command_with_a_line(capsys):
    from agents.sweep.cli import COMMANDS

    with pytest.raises(SystemExit) as stop:
        main(["--help"])
    assert stop.value.code == 0
    out = capsys.readouterr().out
    assert set(COMMANDS) == {"run", "report", "export", "adopt"}
    for name, line in COMMANDS.items():
        assert f"  {name:8s}{line}" in out.splitlines()
    for name in ("report", "export", "adopt"):  # each command's own help answers too
        with pytest.raises(SystemExit):
            main([name, "--help"])
        assert f"usage: python -m agents.sweep {name}" in capsys.readouterr().out


MT10_RECORDS = Path(__file__).resolve().parents[2] / "docs" / "results" / "sweep-mt10"
MT10_GRID = Path(__file__).resolve().parents[2] / "sweeps" / "mt10-100k.toml"


def test_cells_whose_finished_records_are_committed_are_skipped_as_recorded(tmp_path, capsys):
    """``--recorded docs/results/sweep-mt10``: on a fresh root the cells of the committed MT10 records
    are skipped, the others start; a record of a preset since changed (care-mtrl before its switches),
    or one short of its budget, is not its cell's."""
    cells = expand(load_file(MT10_GRID)[0])
    plans = {p.cell.name: p for p in engine.plan_cells(cells, tmp_path / "root", recorded=[MT10_RECORDS])}
    recorded = sorted(n for n, p in plans.items() if p.action == "recorded")
    assert recorded == sorted(
        [f"MT10-v0/{m}/paper/100k/s{s}" for m in ("care-mt10", "sac-mt10") for s in (0, 1, 2)]
        + ["MT10-v0/care-mt10+bcmdp-context/paper/100k/s0"]
        + [f"MT10-v0/sac-notask-mt10/paper/100k/s{s}" for s in (0, 1)]
    )
    assert all(
        p.step == 100_050 and p.describe().startswith("skip (recorded) at 100,050")
        for n, p in plans.items()
        if n in recorded
    )
    assert plans["MT10-v0/care-mtrl-mt10/paper/100k/s0"].action == "start"  # ran the former preset
    assert {p.action for n, p in plans.items() if n not in recorded} == {"start"}
    assert {p.action for p in engine.plan_cells(cells, tmp_path / "root")} == {"start"}

    # the same curve at a cell of twice the budget: half way, so not that cell's finished run
    cell = "MT10-v0/care-mt10/paper/100k/s0"
    longer = Grid(
        presets=("care-mt10",),
        seeds=(0,),
        env_ids=("bcmdp/MT10-v0",),
        steps_per_task=(200_000,),
        experiments=("paper",),
    )
    (long_cell,) = expand([longer])
    shutil.copytree(MT10_RECORDS / cell, tmp_path / "short" / str(long_cell.path))
    config_file = tmp_path / "short" / str(long_cell.path) / "config.json"
    config = json.loads(config_file.read_text())
    config["train"]["steps_per_task"] = 200_000
    config_file.write_text(json.dumps(config))
    (short,) = engine.plan_cells([long_cell], tmp_path / "root", recorded=[tmp_path / "short"])
    assert short.action == "start"
    config["train"]["steps_per_task"] = 100_000  # not the cell's budget: not the cell's run either
    config_file.write_text(json.dumps(config))
    assert (
        engine.plan_cells([long_cell], tmp_path / "root", recorded=[tmp_path / "short"])[0].action == "start"
    )

    assert (
        main(
            [
                "--config",
                str(MT10_GRID),
                "--root",
                str(tmp_path / "root"),
                "--recorded",
                str(MT10_RECORDS),
                "--dry-run",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert f"{cell}" in out and "skip (recorded) at 100,050 steps per task" in out
    assert "18 cells under" in out and "9 recorded, 9 start" in out
