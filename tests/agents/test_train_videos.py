"""The trainer's --video-every: videos of the periodic evaluations in the run folder, the evaluation records
unchanged by them."""

from __future__ import annotations

import json

import imageio.v3 as iio
import pytest

import bcmdp
from agents.train import main
from agents.trainer import TrainConfig, Trainer
from tests.agents.conftest import TINY_CARE


def _run(run_dir, *extra: str) -> dict:
    argv = ["--env-id", "bcmdp/Toy-ZS-v0", "--agent", "care-toy", "--steps-per-task", "150"]
    argv += ["--eval-every", "50", "--eval-episodes", "2", "--run-dir", str(run_dir), "--no-progress"]
    argv += ["--no-interpret", "--no-tensorboard", *TINY_CARE, *extra]
    assert main(argv) == 0
    return json.loads((run_dir / "evaluations.json").read_text())


def test_videos_at_the_evaluations_after_each_multiple_of_video_every(tmp_path):
    filmed = _run(tmp_path / "filmed", "--video-every", "100", "--video-episodes", "2")
    plain = _run(tmp_path / "plain")
    for split in ("train", "test"):  # the numbers are the same with or without videos
        assert [t["successes"] for t in filmed[split]["tasks"]] == [
            t["successes"] for t in plain[split]["tasks"]
        ]
        assert filmed[split]["time_series"] == plain[split]["time_series"]

    videos = tmp_path / "filmed" / "videos"
    assert sorted(p.name for p in videos.iterdir()) == ["step-0", "step-100"]  # not 50 or 150
    suite = bcmdp.get_suite("Toy-ZS")
    for split in ("train", "test"):
        names = {f"{t}-episode{e}.mp4" for t in suite.split(split) for e in (0, 1)}
        assert {p.name for p in (videos / "step-100" / split).iterdir()} == names
    frames = iio.imread(videos / "step-100" / "test" / "mirror-green-episode1.mp4")
    assert frames.shape == (51, 288, 288, 3)


def test_video_settings_are_checked_before_training(tmp_path):
    cfg = TrainConfig(
        env_id="bcmdp/Toy-v0",
        agent="care-toy",
        steps_per_task=50,
        run_dir=str(tmp_path / "r"),
        video_every=10,
    )
    with pytest.raises(ValueError, match="--eval-vector-strategy sync"):
        Trainer(cfg.replace(eval_vector_strategy="async"), quiet=True)
    with pytest.raises(ValueError, match="--video-episodes must be at least 1"):
        Trainer(cfg.replace(video_episodes=0), quiet=True)
