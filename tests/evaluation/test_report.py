"""bcmdp.evaluation.report: only comparable records share a table, and what it tabulates is checked."""

from __future__ import annotations

import json

import pytest

from bcmdp.cli import main as cli_main
from bcmdp.envs.common import fixed_variation
from bcmdp.evaluation import evaluate, save_result
from bcmdp.evaluation.report import ReportError, compare, write_report
from bcmdp.suites import get_suite

TOY = {"env_id": "bcmdp/Toy-ZS-v0", "split": "test"}


def _report(paths, out, capsys):
    code = cli_main(["report", *map(str, paths), "--out", str(out), "--no-plots"])
    return code, capsys.readouterr()


def test_a_record_copied_under_other_seeds_is_refused(tmp_path, capsys):
    record = json.loads(json.dumps(evaluate("oracle", **TOY, protocol="care", seed=0)))
    paths = []
    for seed in (0, 1, 2):  # the same episodes three times, only the seed edited
        path = tmp_path / f"oracle_s{seed}.json"
        path.write_text(json.dumps({**record, "seed": seed}))
        paths.append(path)
    code, out = _report(paths, tmp_path / "r", capsys)
    assert code == 2 and out.out == ""
    err = out.err.strip()
    assert "\n" not in err and "oracle_s0.json (seed 0) and " in err and "oracle_s1.json (seed 1)" in err
    assert "one is a copy of the other with its seed changed" in err
    assert not (tmp_path / "r" / "report.md").exists()


def test_seeds_that_draw_the_same_goals_may_give_the_same_episodes():
    """A deterministic policy on fixed goals gives the same episodes under two seeds that fix the same
    goal for every task: two honest evaluations, not a copy."""
    suite = get_suite("Toy-ZS")
    ids = [suite.task_id(t) for t in suite.split("test")]
    assert [fixed_variation(161, i) for i in ids] == [fixed_variation(427, i) for i in ids]
    records = [evaluate("oracle", **TOY, protocol="care", seed=s) for s in (161, 427)]
    assert records[0]["tasks"] == records[1]["tasks"]
    (comp,) = compare(records)
    assert comp.rows[0].figures["final"]["n_seeds"] == 2


def test_records_of_other_env_settings_never_share_a_table(tmp_path):
    files = []
    for transform in ("none", "center"):
        for seed in (0, 1):
            record = evaluate(
                "oracle",
                **TOY,
                episodes_per_task=2,
                seed=seed,
                env_kwargs={"embedding_transform": transform},
            )
            files.append(save_result(record, tmp_path / f"{transform}_s{seed}.json"))
    comparisons = compare([json.loads(f.read_text()) for f in files])
    assert [c.env_settings["embedding_transform"] for c in comparisons] == ["none", "center"]
    assert all(r.figures["final"]["n_seeds"] == 2 for c in comparisons for r in c.rows)
    md = write_report(files, tmp_path / "r").read_text()
    titles = [line for line in md.splitlines() if line.startswith("## ")]
    assert titles == [
        f"## bcmdp/Toy-ZS-v0, split 'test': protocol 'metaworld' (2 episodes per task, 50 steps, goals "
        f"resample; embedding_transform {t!r})"
        for t in ("none", "center")
    ]
    assert md.count("Env settings (every record): ") == 2 and "embedding\\_transform 'center'" in md
    # each table's plots under their own names, none drawn over another's
    slugs = {c.slug for c in comparisons}
    assert len(slugs) == 2
    assert sorted(p.name for p in (tmp_path / "r").glob("*.png")) == sorted(
        f"{slug}_{kind}.png" for slug in slugs for kind in ("profile", "tasks")
    )


def test_compare_checks_every_record_it_is_given():
    record = json.loads(json.dumps(evaluate("oracle", **TOY, episodes_per_task=2)))
    record["tasks"][0]["episodes"] = 1  # the title would have said 2
    record["tasks"][0]["variations"] = record["tasks"][0]["variations"][:1]
    record["tasks"][0]["successes"] = record["tasks"][0]["successes"][:1]
    record["tasks"][0]["returns"] = record["tasks"][0]["returns"][:1]
    with pytest.raises(ReportError, match=r"record 0 \('oracle'\): .* has 1 episodes; its protocol says 2"):
        compare([record])
