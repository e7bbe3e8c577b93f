"""Videos of evaluation episodes (bcmdp.evaluation.video): real MP4s decoded back, the record unchanged,
the CLI flags, and the error without a usable OpenGL backend."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import imageio.v3 as iio
import numpy as np
import pytest

import bcmdp  # noqa: F401  (registers the ids)
from bcmdp.cli import main
from bcmdp.evaluation import evaluate, protocol, video_name

TOY_ZS_TEST = ("reach-yellow", "halfway-blue", "mirror-green")


def numbers(record) -> dict:
    """Everything in a record but the ``run`` section (wall time, creation time, throughput)."""
    return {k: v for k, v in dict(record).items() if k != "run"}


def band_is_green(frame: np.ndarray) -> bool:
    """Whether the text band at the top holds the green 'success: yes' line."""
    band = frame[: frame.shape[0] // 6].astype(int)
    return bool(((band[..., 1] > 170) & (band[..., 0] < 150) & (band[..., 2] < 150)).sum() > 20)


def test_toy_videos_one_per_task_and_episode_and_the_record_is_unchanged(tmp_path):
    kwargs = {"split": "test", "seed": 3, "episodes_per_task": 3}
    plain = evaluate("oracle", "bcmdp/Toy-ZS-v0", **kwargs)
    filmed = evaluate("oracle", "bcmdp/Toy-ZS-v0", **kwargs, video_dir=tmp_path, video_episodes=2)
    assert numbers(filmed) == numbers(plain)

    expected = {video_name(t, e) for t in TOY_ZS_TEST for e in range(2)}  # capped at 2 of 3 episodes
    assert {p.name for p in tmp_path.iterdir()} == expected  # no temporary files left
    frames = iio.imread(tmp_path / video_name("halfway-blue", 1))
    assert frames.shape == (51, 288, 288, 3)  # reset + 50 steps; the 96-pixel toy frame enlarged 3x
    # the oracle succeeds during the episode: the success line turns green and stays green
    green = [band_is_green(f) for f in frames]
    assert not green[0] and green[-1] and green == sorted(green)
    assert frames[0][:20].mean() < frames[0][100:].mean()  # the dark band behind the text


def test_metaworld_video_from_offscreen_rendering(tmp_path):
    kwargs = {
        "seed": 0,
        "episodes_per_task": 1,
        "max_episode_steps": 10,
        "env_kwargs": {"task": "reach", "width": 64, "height": 64},
    }
    plain = evaluate("oracle", "bcmdp/MT1-v0", **kwargs)
    filmed = evaluate("oracle", "bcmdp/MT1-v0", **kwargs, video_dir=tmp_path)
    assert numbers(filmed) == numbers(plain)
    frames = iio.imread(tmp_path / "reach-episode0.mp4")
    assert frames.shape == (11, 256, 256, 3)  # 64 x 64 renders enlarged 4x for the text
    assert frames[-1][64:].std() > 10  # a rendered scene, not a blank frame
    assert iio.immeta(tmp_path / "reach-episode0.mp4")["fps"] == 80  # Meta-World's render_fps: real time


def test_several_metaworld_envs_in_one_process_each_render_their_own_scene():
    """Each simulator has its own OpenGL context; rendering one after another made another must still
    draw its own scene (the sync vector env of a video renders its sub-envs in turn)."""
    envs = [
        gym.make("bcmdp/MT1-v0", task=t, render_mode="rgb_array", width=64, height=64)
        for t in ("drawer-open", "window-open")
    ]
    for env in envs:
        env.reset(seed=0)
    first = envs[0].render()
    other = envs[1].render()  # a second context, made current
    again = envs[0].render()
    np.testing.assert_array_equal(again, first)
    assert not np.array_equal(other, first)
    for env in envs:
        env.close()


def test_cli_writes_videos_and_says_where(tmp_path, capsys):
    out = tmp_path / "r.json"
    argv = [
        "evaluate",
        "--policy",
        "random",
        "--env",
        "bcmdp/Toy-ZS-v0",
        "--split",
        "test",
        "--episodes",
        "1",
    ]
    assert main([*argv, "--no-progress", "--video", str(tmp_path / "v"), "--out", str(out)]) == 0
    assert "videos: 3 in" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "v").iterdir()) == sorted(video_name(t, 0) for t in TOY_ZS_TEST)


def test_a_metaworld_video_from_the_cli_exits_without_a_teardown_traceback(tmp_path):
    """The evaluation closes its env; the closed viewers' OpenGL contexts must not be freed a second time
    when the garbage collector reaches them at interpreter exit (a traceback per sub-env before)."""
    cmd = [sys.executable, "-m", "bcmdp.cli", "evaluate", "--policy", "oracle", "--env", "bcmdp/MT1-v0"]
    cmd += ["--task", "reach", "--episodes", "1", "--steps", "5", "--no-progress", "--video", str(tmp_path)]
    cmd += ["--env-kwargs", '{"width": 32, "height": 32}', "--out", str(tmp_path / "r.json")]
    result = subprocess.run(cmd, capture_output=True, text=True, cwd=Path(__file__).parents[2], timeout=300)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / video_name("reach", 0)).is_file()
    assert "Exception ignored" not in result.stderr and "Traceback" not in result.stderr, result.stderr


def test_video_settings_that_cannot_work_are_refused(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="vector_strategy='sync'"):
        evaluate(
            "oracle",
            "bcmdp/MT1-v0",
            env_kwargs={"task": "reach"},
            vector_strategy="async",
            video_dir=tmp_path,
        )
    with pytest.raises(ValueError, match="video_episodes must be at least 1"):
        evaluate("oracle", "bcmdp/Toy-v0", episodes_per_task=1, video_dir=tmp_path, video_episodes=0)
    with pytest.raises(ValueError, match="workers=1"):
        evaluate("oracle", "bcmdp/MT1-v0", env_kwargs={"task": "reach"}, workers=2, video_dir=tmp_path)
    monkeypatch.setattr(protocol, "usable_cores", lambda: 2)  # the default for Meta-World on several cores
    with pytest.warns(UserWarning, match="one worker per core"):
        assert protocol._video_workers(None, None, "metaworld", 10) == 1
    assert protocol._video_workers(None, None, "toy", 12) == 1  # one process anyway: nothing to say


def test_without_a_usable_opengl_backend_the_error_names_the_package(tmp_path):
    """MUJOCO_GL=glfw needs a display; without one no OpenGL context can be made, as on a machine without
    any OpenGL library. The CLI says what to install and leaves no partial video."""
    env = {
        k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "PYOPENGL_PLATFORM")
    }
    env["MUJOCO_GL"] = "glfw"
    videos = tmp_path / "v"
    cmd = [sys.executable, "-m", "bcmdp.cli", "evaluate", "--policy", "oracle", "--env", "bcmdp/MT1-v0"]
    cmd += ["--task", "reach", "--episodes", "1", "--steps", "5", "--no-progress", "--video", str(videos)]
    cmd += ["--env-kwargs", '{"width": 64, "height": 64}', "--out", str(tmp_path / "r.json")]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=Path(__file__).parents[2])
    assert result.returncode == 2, result.stderr
    assert "offscreen rendering could not start (MUJOCO_GL=glfw" in result.stderr
    assert "apt-get install libosmesa6" in result.stderr
    assert not (tmp_path / "r.json").exists() and list(videos.iterdir()) == []
