"""`bcmdp evaluate` and `bcmdp report`: the round trip, the progress bar, and one-line errors."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from bcmdp.cli import main
from bcmdp.evaluation import load_result

ENV = ["--env", "bcmdp/Toy-ZS-v0", "--split", "test"]


def run(*argv: str) -> int:
    return main(list(argv))


def test_evaluate_then_report_round_trip(tmp_path, capsys) -> None:
    files = []
    for seed in range(3):
        for policy in ("random", "oracle"):
            out = tmp_path / f"{policy}_{seed}.json"
            assert run("evaluate", "--policy", policy, *ENV, "--seed", str(seed), "--out", str(out)) == 0
            files.append(out)
    captured = capsys.readouterr()
    assert "evaluating" in captured.err and "150/150" in captured.err  # tqdm bar: 3 tasks x 50 episodes
    assert "mean success 1.000 over 3 tasks" in captured.out
    record = load_result(tmp_path / "oracle_1.json")
    assert record["seed"] == 1 and record["method"] == "oracle" and record["protocol"]["name"] == "metaworld"

    report_dir = tmp_path / "report"
    assert run("report", *map(str, files), "--out", str(report_dir)) == 0
    md = (report_dir / "report.md").read_text()
    rows = {line.split("|")[1].strip(): line for line in md.splitlines() if line.startswith("| ")}
    assert "1.000 ± 0.000" in rows["oracle"] and "ref" in rows["oracle"]
    random_cells = [c.strip() for c in rows["random"].split("|")]
    assert random_cells[2] == "3" and random_cells[4] == "*"  # 3 seeds, significantly below the oracle
    assert "IQM [95% CI]" in md and "protocol 'metaworld'" in md
    pngs = sorted(p.name for p in report_dir.glob("*.png"))
    assert pngs == ["Toy-ZS-v0_test_metaworld_profile.png", "Toy-ZS-v0_test_metaworld_tasks.png"]
    for name in pngs:
        data = (report_dir / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
        assert f"]({name})" in md


def test_report_with_time_series_draws_learning_curves(tmp_path) -> None:
    from bcmdp.envs.toy import oracle_action
    from bcmdp.evaluation import evaluate, save_result, training_record

    for seed in range(2):
        evals = [
            (
                steps,
                evaluate(
                    lambda o, s=s: s * oracle_action(o),
                    "Toy-ZS-v0",
                    split="test",
                    seed=seed,
                    method="learner",
                ),
            )
            for steps, s in ((1000, 0.0), (2000, 1.0), (3000, 0.0))
        ]
        save_result(training_record(evals), tmp_path / f"learner_{seed}.json")
    assert (
        run("report", *(str(tmp_path / f"learner_{s}.json") for s in range(2)), "--out", str(tmp_path)) == 0
    )
    md = (tmp_path / "report.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| learner"))
    assert "| 0.000 ± 0.000 |" in row and "| 1.000 ± 0.000 † (2000) |" in row  # final vs best, both shown
    assert "best mean over training, every evaluation (steps/task)" in md  # too short for 10,000 steps
    assert "† Best over training over fewer than 10 seeds: biased upward" in md
    assert (tmp_path / "Toy-ZS-v0_test_metaworld_curves.png").stat().st_size > 10_000


def test_report_gives_the_best_over_training_at_both_cadences(tmp_path) -> None:
    """Records evaluated every 10,000 steps per task (150-step episodes): the best over training at the
    paper's cadence and at the released loop's (0, 30,000, 60,000), from the same records."""
    from bcmdp.envs.toy import oracle_action
    from bcmdp.evaluation import evaluate, save_result, training_record

    scale = {0: 0.0, 10050: 0.0, 20100: 0.0, 30000: 0.0, 40050: 1.0, 50100: 0.0, 60000: 0.0}
    for seed in range(2):
        evals = [
            (steps, evaluate(lambda o, s=s: s * oracle_action(o), "Toy-ZS-v0", split="test", seed=seed))
            for steps, s in scale.items()
        ]
        save_result(training_record(evals), tmp_path / f"learner_{seed}.json")
    files = [str(tmp_path / f"learner_{s}.json") for s in range(2)]
    assert run("report", *files, "--out", str(tmp_path), "--no-plots") == 0
    md = (tmp_path / "report.md").read_text()
    header = next(line for line in md.splitlines() if line.startswith("| method"))
    assert "every 10,000 steps (the paper's cadence)" in header and "every 30,000 steps" in header
    assert "every evaluation" not in header  # the same points as the paper's cadence
    cells = [c.strip() for c in next(line for line in md.splitlines() if line.startswith("| ")
             and not line.startswith("| method")).split("|")]  # fmt: skip
    assert cells[6] == "1.000 ± 0.000 † (40050)"
    assert cells[7].endswith("† (0)") and not cells[7].startswith("1.000")  # never at 40,050


def test_report_keeps_different_protocols_apart(tmp_path) -> None:
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert (
        run("evaluate", "--policy", "oracle", *ENV, "--episodes", "4", "--no-progress", "--out", str(a)) == 0
    )
    assert (
        run("evaluate", "--policy", "oracle", *ENV, "--protocol", "care", "--no-progress", "--out", str(b))
        == 0
    )
    assert run("report", str(a), str(b), "--out", str(tmp_path / "r"), "--no-plots") == 0
    md = (tmp_path / "r" / "report.md").read_text()
    assert md.count("\n## ") == 2 and "protocol 'care'" in md and "overrides {'episodes_per_task': 4}" in md
    assert not list((tmp_path / "r").glob("*.png"))


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["evaluate", "--policy", "oracle", "--env", "Toy-ZZ-v0"], "did you mean 'bcmdp/Toy-ZS-v0'"),
        (["evaluate", "--policy", "oracle", "--env", "Toy-ZS-v0", "--split", "tset"], "did you mean 'test'"),
        (["evaluate", "--policy", "nosuchmod:act", "--env", "Toy-v0"], "cannot import 'nosuchmod'"),
        (
            ["evaluate", "--policy", "oracle", "--env", "Toy-v0", "--protocol", "mw"],
            "unknown evaluation protocol",
        ),
        (
            ["evaluate", "--policy", "oracle", "--env", "Toy-v0", "--env-kwargs", "{x"],
            "--env-kwargs is not JSON",
        ),
    ],
    ids=["env-id", "split", "policy", "protocol", "env-kwargs"],
)
def test_bad_evaluate_input_is_a_one_line_error(tmp_path, capsys, argv, message) -> None:
    out = tmp_path / "r.json"
    assert run(*argv, "--no-progress", "--out", str(out)) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and err.startswith("bcmdp evaluate: error:") and "\n" not in err
    assert not out.exists()


def test_report_rejects_foreign_files_in_one_line(tmp_path, capsys) -> None:
    foreign = tmp_path / "metrics.json"
    foreign.write_text(json.dumps({"accuracy": 0.9}))
    assert run("report", str(foreign), "--out", str(tmp_path / "r")) == 2
    err = capsys.readouterr().err.strip()
    assert "metrics.json: not a bcmdp result record" in err and "bcmdp evaluate" in err and "\n" not in err


def test_interrupted_evaluate_writes_nothing(tmp_path) -> None:
    policy = tmp_path / "stopper.py"
    policy.write_text(
        textwrap.dedent(
            """
            import numpy as np
            calls = [0]
            def act(obs):
                calls[0] += 1
                if calls[0] == 120:
                    raise KeyboardInterrupt
                return np.zeros((len(obs["observation"]), 2))
            """
        )
    )
    out = tmp_path / "r.json"
    out.write_text("an older result")
    cmd = [
        sys.executable,
        "-m",
        "bcmdp.cli",
        "evaluate",
        "--policy",
        f"{policy}:act",
        *ENV,
        "--out",
        str(out),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 130, proc.stderr
    assert f"interrupted; {out} was not written" in proc.stderr
    assert out.read_text() == "an older result"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json", "stopper.py"]


def test_report_plots_show_a_zero_and_count_seeds_in_words(tmp_path, saved_figures) -> None:
    files = [tmp_path / "zeros.json", tmp_path / "oracle_0.json", tmp_path / "oracle_1.json"]
    for path, policy, seed in zip(files, ("zeros", "oracle", "oracle"), (0, 0, 1)):
        argv = ["evaluate", "--policy", policy, *ENV, "--episodes", "2", "--seed", str(seed)]
        assert run(*argv, "--no-progress", "--out", str(path)) == 0
    assert run("report", *map(str, files), "--out", str(tmp_path / "r")) == 0
    (bars,) = [f.axes[0] for f in saved_figures if f.axes[0].get_title().startswith("Per-task success")]
    (profile,) = [f.axes[0] for f in saved_figures if f.axes[0].get_title().startswith("Performance")]
    legend = [t.get_text() for t in bars.get_legend().get_texts()]
    assert legend == ["oracle (2 seeds)", "zeros (1 seed)"]
    assert [t.get_text() for t in profile.get_legend().get_texts()] == legend
    # the zero bars show: a line at 0 in the method's colour, above the bottom of the axes
    zeros_colour = bars.patches[-1].get_facecolor()
    tops = [c for c in bars.collections if np.allclose(c.get_colors()[0], zeros_colour)]
    assert tops and all(seg[0][1] == 0.0 for seg in tops[0].get_segments())
    assert bars.get_ylim()[0] < 0 and profile.get_ylim()[0] < 0


def test_a_notice_is_one_plain_line_not_a_python_warning(tmp_path) -> None:
    """A warning the evaluation raises (here: actions clipped into the action space) reaches the user of
    the command line as one line ``bcmdp evaluate: warning: ...``, without Python's file, line number,
    category and source line."""
    policy = tmp_path / "big.py"
    policy.write_text(
        "import numpy as np\n\n\ndef act(obs):\n"
        "    return np.full((len(obs['observation']), 2), 3.0, dtype=np.float32)\n"
    )
    cmd = [sys.executable, "-m", "bcmdp.cli", "evaluate", "--policy", f"{policy}:act", *ENV]
    cmd += ["--episodes", "1", "--no-progress", "--out", str(tmp_path / "r.json")]
    result = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("bcmdp evaluate: warning: policy action [3.0, 3.0] for task")
    assert "clipped into it" in lines[0] and "Warning" not in lines[0] and ".py:" not in lines[0]


def test_report_titles_fit_in_their_figures(tmp_path, saved_figures) -> None:
    """Three tasks and a long method name in the legend beside the axes leave narrow axes; the centred
    title above them used to run off the figure's left edge ("er-task success: ...")."""
    files = [tmp_path / "oracle.json", tmp_path / "mine.json"]
    agent = f"{Path(__file__).parents[1] / 'examples' / 'my_agents.py'}:MyAgent"
    for path, policy in zip(files, ("oracle", agent)):
        argv = ["evaluate", "--policy", policy, *ENV, "--episodes", "1", "--method", Path(policy).name]
        assert run(*argv, "--no-progress", "--out", str(path)) == 0
    assert run("report", *map(str, files), "--out", str(tmp_path / "r")) == 0
    assert len(saved_figures) == 2  # the per-task bars and the performance profile
    for fig in saved_figures:
        ax = fig.axes[0]
        title, whole = ax.title.get_window_extent(), fig.bbox
        assert title.x0 >= whole.x0 and title.x1 <= whole.x1, (ax.get_title(), title, whole)


def test_out_that_is_not_a_regular_file_is_refused_before_evaluating_and_a_link_is_written_through(
    tmp_path, capsys
) -> None:
    policy = tmp_path / "noisy.py"  # importing it would leave a mark: the evaluation had begun
    policy.write_text(
        f"from pathlib import Path\nPath({str(tmp_path / 'imported')!r}).write_text('x')\n"
        "def act(obs):\n    return obs['observation'][:, :2] * 0\n"
    )
    argv = ["evaluate", "--policy", f"{policy}:act", *ENV, "--episodes", "1", "--no-progress"]
    fifo = tmp_path / "result.json"
    os.mkfifo(fifo)
    assert run(*argv, "--out", str(fifo)) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        f"bcmdp evaluate: error: {fifo} is a named pipe (FIFO), not a regular file; bcmdp writes only "
        "regular files and replaces nothing else: give another path"
    )
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode) and not (tmp_path / "imported").exists()

    real = tmp_path / "results" / "mine.json"
    real.parent.mkdir()
    link = tmp_path / "latest.json"
    link.symlink_to(real)
    assert run(*argv, "--out", str(link)) == 0
    assert link.is_symlink() and load_result(real)["method"]
