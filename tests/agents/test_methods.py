"""Every method of the registry through the whole pipeline on the toy: ``python -m agents.train --agent
NAME`` (its family name picks its toy preset), an interrupted and resumed run equal to the uninterrupted
one, and ``bcmdp evaluate --policy RUN_DIR`` on held-out tasks. Tiny sizes: seconds per method."""

from __future__ import annotations

import json

import pytest
import torch

from agents.checkpoint import load_checkpoint
from agents.registry import PRESETS
from agents.train import main
from agents.trainer import TrainConfig, Trainer
from bcmdp import cli
from tests._runs import tiny_config

FAMILIES = sorted(name.removesuffix("-toy") for name in PRESETS if name.endswith("-toy"))
COMMON = (
    "hidden_dim=16",
    "hidden_layers=1",
    "batch_per_task=4",
    "init_steps=8",
    "buffer_capacity=2400",
    "num_threads=1",
)
EXTRA = {f: ("n_experts=2",) for f in ("care", "care-mh", "sac-me")} | {"soft-mod": ("module_dim=8",)}
NO_MT50 = {"care-manual"}
"""Families without an MT50 preset: the paper's manual map of tasks to encoders covers MT10 only."""


def overrides(family: str) -> tuple[str, ...]:
    return COMMON + EXTRA.get(family, ())


def config(run_dir, family: str) -> TrainConfig:
    """The zero-shot toy with resampled layouts, 30 steps per task of 10-step episodes, tiny networks."""
    return tiny_config(
        run_dir,
        env_id="bcmdp/Toy-ZS-v0",
        agent=family,
        steps_per_task=30,
        max_episode_steps=10,
        goals="resample",
        seed=1,
        agent_overrides=overrides(family),
    )


def test_every_family_has_toy_mt10_and_mt50_presets() -> None:
    assert len(FAMILIES) >= 13
    for family in FAMILIES:
        assert f"{family}-mt10" in PRESETS and (f"{family}-mt50" in PRESETS) is (family not in NO_MT50), (
            family
        )


@pytest.mark.parametrize("family", FAMILIES)
def test_method_trains_resumes_exactly_and_is_evaluated_by_bcmdp(family, tmp_path) -> None:
    cfg = config(tmp_path / "full", family)
    argv = ["--env-id", cfg.env_id, "--agent", family, "--steps-per-task", "30", "--max-episode-steps", "10"]
    argv += ["--goals", "resample", "--seed", "1", "--eval-every", "0", "--eval-episodes", "1"]
    argv += ["--run-dir", cfg.run_dir, "--no-progress", "--no-interpret", "--no-tensorboard"]
    for item in cfg.agent_overrides:
        argv += ["--set", item]
    assert main(argv) == 0  # python -m agents.train --agent FAMILY
    full = load_checkpoint(tmp_path / "full")
    assert json.loads(full["config"]["preset"]) == f"{family}-toy"

    part_cfg = config(tmp_path / "part", family)
    first = Trainer(part_cfg, stop_after_steps=10, quiet=True)
    assert first.run()["stopped_early"] and first.step == 10
    first.close()
    rest = Trainer(part_cfg, resume=True, quiet=True)
    rest.run()
    rest.close()
    part = load_checkpoint(tmp_path / "part")
    assert part["counters"]["step"] == full["counters"]["step"] == 30
    for key in ("nets", "critic_target", "encoder_target"):
        for k, v in full["agent"][key].items():
            torch.testing.assert_close(part["agent"][key][k], v, rtol=0, atol=0, msg=f"{key}.{k}")
    for name, opt in full["agent"]["optimizers"].items():
        for pid, st in opt["state"].items():
            torch.testing.assert_close(
                part["agent"]["optimizers"][name]["state"][pid]["exp_avg"], st["exp_avg"]
            )
    assert torch.equal(part["buffer"]["state"], full["buffer"]["state"])
    assert full["agent"]["num_updates"] == part["agent"]["num_updates"] > 0

    # the run folder is a policy for bcmdp's evaluation, on tasks it never trained on
    results = []
    for run in ("full", "part"):
        out = tmp_path / f"{run}.json"
        argv = ["evaluate", "--policy", str(tmp_path / run), "--env", "bcmdp/Toy-ZS-v0", "--split", "test"]
        assert cli.main([*argv, "--episodes", "1", "--out", str(out), "--no-progress"]) == 0
        results.append(json.loads(out.read_text()))
    assert results[0]["overall"]["n_tasks"] == 3
    assert [t["returns"] for t in results[0]["tasks"]] == [t["returns"] for t in results[1]["tasks"]]
