"""The ``bcmdp`` command line, run as a user runs it (a subprocess through the console script)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest


def bcmdp(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    exe = shutil.which("bcmdp") or sys.executable
    cmd = [exe, *args] if exe != sys.executable else [exe, "-m", "bcmdp.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **(env or {})}, timeout=300)


def test_list_shows_every_id_and_split():
    out = bcmdp("list", "--tasks")
    assert out.returncode == 0, out.stderr
    for env_id in ("bcmdp/MT10-v0", "bcmdp/MT50-ZS-v0", "bcmdp/ML45-ZS-v0", "bcmdp/Toy-ZS-v0"):
        assert env_id in out.stdout
    assert "train (8), test (2)" in out.stdout
    assert "plate-slide-back" in out.stdout


def test_describe_shows_tasks_splits_and_model():
    out = bcmdp("describe", "MT10-ZS-v0")
    assert out.returncode == 0, out.stderr
    assert "all-MiniLM-L6-v2 (384-d)" in out.stdout
    assert "[4] drawer-open  (test)" in out.stdout
    assert "skills:" in out.stdout and "object_1:" in out.stdout


def test_describe_unknown_id_names_the_closest():
    out = bcmdp("describe", "bcmdp/MT10-ZZ-v0")
    assert out.returncode == 2
    assert "did you mean 'bcmdp/MT10-ZS-v0'" in out.stderr


def test_embed_computes_and_caches_a_table(tiny_model_dir, tmp_path):
    cache = tmp_path / "cache"
    out = bcmdp("embed", "--model", str(tiny_model_dir), "--suite", "MT10", "--cache-dir", str(cache))
    assert out.returncode == 0, out.stderr
    assert "embedded 10 task descriptions" in out.stdout and "32-d" in out.stdout
    files = [p for p in cache.rglob("*") if p.is_file()]
    assert files, "nothing was cached"
    from bcmdp.embeddings import embed_tasks
    from bcmdp.suites import SUITES

    table = embed_tasks(list(SUITES["MT10"].tasks), model=str(tiny_model_dir), cache_dir=str(cache))
    assert table.shape == (10, 32)
    np.testing.assert_allclose(np.linalg.norm(table, axis=1), 1.0, atol=1e-5)


def test_embed_missing_model_is_a_one_line_error(tmp_path):
    out = bcmdp("embed", "--model", str(tmp_path / "nope"), "--cache-dir", str(tmp_path))
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and "error" in out.stderr


@pytest.mark.parametrize("env_id", ["bcmdp/MT10-v0"])
def test_demo_runs_the_scripted_policies_and_explains_a_failure(env_id):
    """At seed 0 door-open draws goal variation 40, one of the four of its 50 that Meta-World's scripted
    policy does not solve (in 150 steps or 500): the demo says so, measured over all 50."""
    out = bcmdp("demo", env_id, "--steps", "150")
    assert out.returncode == 0, out.stderr
    rate = float(out.stdout.split("success rate ")[1].split(";")[0])
    assert rate >= 0.9, out.stdout
    assert "door-open                success=0  return=   536.9  goal variation 40" in out.stdout
    assert (
        "door-open: success 0 is Meta-World's scripted policy failing on goal variation 40: it solves 46 of "
        "door-open's 50 variations in 150 steps, all but 20, 25, 35, 40 (measured just now)" in out.stdout
    )


def test_help_shows_each_default_once_and_percent_signs_as_written():
    from bcmdp.cli import build_parser

    parser = build_parser()
    (sub,) = [a for a in parser._actions if a.dest == "command"]
    for name, command in sub.choices.items():
        text = command.format_help()
        assert "(default: None)" not in text and "%%" not in text, name
        for action in command._actions:
            assert action.help, f"bcmdp {name} {action.option_strings or action.dest} has no help"
    assert "95% bootstrap CI" in " ".join(sub.choices["report"].format_help().split())


def test_output_into_a_closed_pipe_ends_quietly():
    # describe writes tens of kilobytes: far more than one write, so the pipe closes while it still writes
    exe = shutil.which("bcmdp")
    cmd = " ".join([exe or f"{sys.executable} -m bcmdp.cli", "describe", "bcmdp/MT50-v0"]) + " | head -n 1"
    out = subprocess.run(["bash", "-o", "pipefail", "-c", cmd], capture_output=True, text=True, timeout=120)
    assert out.stdout.count("\n") == 1
    assert out.stderr == "", out.stderr  # no BrokenPipeError traceback
    assert out.returncode in (0, 141)  # 141 = 128 + SIGPIPE, as `yes | head` gives


def test_an_error_inside_the_policy_shows_where_it_came_from(tmp_path):
    policy = tmp_path / "my_agent.py"
    policy.write_text(
        "import numpy as np\n"
        "\n"
        "def features(obs):\n"
        "    return np.ones((3, 5)) @ obs['observation']  # a shape mistake in the user's code\n"
        "\n"
        "def act(obs):\n"
        "    return features(obs)\n"
    )
    argv = ["evaluate", "--policy", f"{policy}:act", "--env", "Toy-ZS-v0", "--split", "test"]
    argv += ["--no-progress", "--out", str(tmp_path / "r.json")]
    out = bcmdp(*argv)
    assert out.returncode == 2
    err = out.stderr
    assert "the policy raised ValueError in __call__(obs) at step 0 of episode 0" in err
    assert "tasks 'reach-yellow', 'halfway-blue', 'mirror-green'" in err
    assert f'File "{policy}", line 7, in act' in err and f'File "{policy}", line 4, in features' in err
    assert "bcmdp/evaluation" not in err and "--debug shows the full traceback" in err
    full = bcmdp(*argv, "--debug")
    assert full.returncode == 1 and "Traceback (most recent call last)" in full.stderr
    assert "bcmdp/evaluation/protocol.py" in full.stderr and "PolicyFailure" in full.stderr
    assert not (tmp_path / "r.json").exists()


def test_a_key_error_in_the_policy_is_reported_like_any_other(tmp_path):
    policy = tmp_path / "keys.py"
    policy.write_text("def act(obs):\n    return obs['one_hot']\n")
    out = bcmdp("evaluate", "--policy", f"{policy}:act", "--env", "Toy-v0", "--no-progress", "--out",
                str(tmp_path / "r.json"))  # fmt: skip
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "the policy raised KeyError in __call__(obs) at step 0" in out.stderr
    assert f'File "{policy}", line 2, in act' in out.stderr


def test_rendering_envs_left_open_or_closed_exit_without_a_teardown_traceback():
    import ctypes.util

    code = (
        "import gymnasium as gym, bcmdp\n"
        "def render_and_drop():\n"  # an env dropped unclosed: its simulator outlives it in a cycle
        "    env = gym.make('bcmdp/MT1-v0', task='drawer-open', render_mode='rgb_array', width=32)\n"
        "    env.reset(seed=0)\n"
        "    env.render()\n"
        "render_and_drop()\n"
        "vec = gym.make_vec('bcmdp/MT1-v0', task='push', render_mode='rgb_array', width=32, height=32)\n"
        "vec.reset(seed=0)\n"
        "vec.render()\n"
        "vec.close()\n"  # closed, as bcmdp evaluate --video closes it: the closed viewers' free is spent
        "env = gym.make('bcmdp/MT1-v0', task='reach', render_mode='rgb_array', width=32, height=32)\n"
        "env.reset(seed=0)\n"
        "print(env.render().shape)\n"  # and no env.close(): Python's exit must tidy up
    )
    backends = [b for b, lib in (("osmesa", "OSMesa"), ("egl", "EGL")) if ctypes.util.find_library(lib)]
    assert backends, "neither OSMesa nor EGL is installed (CI installs libosmesa6)"
    plain = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    for backend in [None, *backends]:  # None: bcmdp picks the backend itself (what most users get)
        env = plain if backend is None else {**plain, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
        cmd = [sys.executable, "-c", code]
        out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
        if out.returncode != 0 and backend == "egl" and "(32, 32, 3)" not in out.stdout:
            continue  # no usable EGL display on this machine
        assert out.stdout.strip() == "(32, 32, 3)", out.stderr
        assert "Traceback" not in out.stderr and "Exception ignored" not in out.stderr, (backend, out.stderr)
