"""A trained agent is a bcmdp Policy: loaded from a run folder or checkpoint, evaluated by bcmdp."""

from __future__ import annotations

import json

import gymnasium as gym
import matplotlib.colors
import numpy as np
import pytest

import bcmdp
import bcmdp.evaluation
from agents import interpret
from agents.policy import RUN_LOADER, AgentPolicy, load_run_policy
from agents.trainer import TrainConfig, Trainer
from bcmdp import cli
from bcmdp.evaluation import Policy, evaluate

TINY = (
    "hidden_dim=32",
    "hidden_layers=1",
    "batch_per_task=8",
    "init_steps=40",
    "n_experts=3",
    "buffer_capacity=12000",
    "num_threads=1",
)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A short Toy-ZS run (trained on the train split); returns (run folder, trainer)."""
    run = tmp_path_factory.mktemp("policy") / "run"
    cfg = TrainConfig(
        env_id="bcmdp/Toy-ZS-v0",
        agent="care-toy",
        steps_per_task=100,
        eval_every=0,
        eval_episodes=1,
        run_dir=str(run),
        seed=3,
        interpret=False,
        tensorboard=False,
        progress=False,
        agent_overrides=TINY,
    )
    trainer = Trainer(cfg, quiet=True)
    trainer.run()
    trainer.close()
    return run, trainer


def _obs(split: str):
    envs = gym.make_vec("bcmdp/Toy-ZS-v0", split=split)
    obs, _ = envs.reset(seed=11)
    envs.close()
    return obs


@pytest.mark.parametrize("which", ["run dir", "checkpoint file"])
def test_loaded_policy_acts_like_the_trained_agent(trained, which):
    run, trainer = trained
    policy = load_run_policy(run if which == "run dir" else run / "checkpoint.pt")
    assert isinstance(policy, Policy) and callable(policy.reset)
    for split in ("train", "test"):  # held-out tasks: ids the agent never trained on
        obs = _obs(split)
        actions = policy(obs)
        assert actions.shape == (len(obs["task_id"]), 2) and actions.dtype == np.float32
        np.testing.assert_array_equal(actions, trainer.agent.act(obs, deterministic=True))
    # deterministic, and not a constant: the actions depend on the state
    np.testing.assert_array_equal(policy(obs), policy(obs))
    assert not np.allclose(actions[0], actions[1])


def test_bcmdp_evaluate_takes_a_run_folder(trained, tmp_path):
    run, trainer = trained
    record = evaluate(str(run), "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=2, protocol="care")
    direct = evaluate(
        AgentPolicy(trainer.agent), "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=2, protocol="care"
    )
    assert [t["task"] for t in record["tasks"]] == [t["task"] for t in direct["tasks"]]
    assert [t["returns"] for t in record["tasks"]] == [t["returns"] for t in direct["tasks"]]

    out = tmp_path / "result.json"
    argv = ["evaluate", "--policy", str(run), "--env", "bcmdp/Toy-ZS-v0", "--split", "test"]
    argv += ["--episodes", "1", "--out", str(out), "--no-progress"]
    assert cli.main(argv) == 0
    saved = json.loads(out.read_text())
    assert saved["split"] == "test" and saved["overall"]["n_tasks"] == len(record["tasks"])


def test_bcmdp_finds_the_agents_loader_through_its_entry_point_and_by_content(trained, tmp_path):
    from bcmdp.evaluation.policy import LOADER_GROUP, entry_point_loaders

    run, trainer = trained
    loaders = dict(entry_point_loaders())
    assert loaders["agents"] is RUN_LOADER, f"the {LOADER_GROUP} entry point is not installed"
    # a checkpoint is recognised by its content, whatever it is called (a torch file is a zip too)
    renamed = tmp_path / "model.zip"
    renamed.write_bytes((run / "checkpoint.pt").read_bytes())
    assert RUN_LOADER.claims(str(renamed)) and RUN_LOADER.claims(str(run))
    assert not RUN_LOADER.claims(str(tmp_path)) and not RUN_LOADER.claims(str(run / "eval.csv"))
    obs = _obs("test")
    policy = bcmdp.evaluation.load_policy(str(renamed), None)
    np.testing.assert_array_equal(policy(obs), trainer.agent.act(obs, deterministic=True))


def test_agent_policy_refuses_observations_it_cannot_read(trained):
    _, trainer = trained
    policy = AgentPolicy(trainer.agent, name="care")
    obs = _obs("train")
    with pytest.raises(KeyError, match="language embedding"):
        policy({k: v for k, v in obs.items() if k != "embedding"})
    with pytest.raises(ValueError, match="same suite"):
        policy({**obs, "task_id": obs["task_id"] + 100})


def test_interpret_cli_writes_the_figures_from_a_checkpoint(trained, tmp_path, capsys, saved_figures):
    run, trainer = trained
    assert interpret.main([str(run), "--out", str(tmp_path)]) == 0
    labelled = 0
    for fig in saved_figures:  # every cell label is legible: big enough, and dark on light or light on dark
        for ax in fig.axes:
            if not ax.get_images():
                continue  # a colour bar
            image = ax.get_images()[0]
            for text in ax.texts:
                col, row = (round(v) for v in text.get_position())
                cell = image.cmap(image.norm(image.get_array()[row, col]))
                contrast = abs(_luminance(cell) - _luminance(matplotlib.colors.to_rgba(text.get_color())))
                assert contrast > 0.4 and text.get_fontsize() >= 6.5, (text.get_text(), text.get_color())
                labelled += 1
    assert labelled == 12 * 3 + 2 * 12 * 12  # attention (12 tasks x 3 encoders) and both similarity panels
    for name in ("attention.png", "similarity.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"
    data = json.loads((tmp_path / "interpret.json").read_text())
    sim = np.asarray(data["pretrained_similarity"])
    np.testing.assert_allclose(np.diag(sim), 1.0, rtol=1e-6)
    np.testing.assert_allclose(sim, sim.T)
    att = np.asarray(data["attention"])
    assert att.shape == (12, 3)
    np.testing.assert_allclose(att.sum(1), 1.0, rtol=1e-5)
    # the attention of a task follows its context: tasks differ in their weights
    assert np.ptp(att, axis=0).max() > 1e-4
    z = trainer.agent.encoder.context_representations(interpret.suite_embeddings(trainer.suite))
    np.testing.assert_allclose(
        np.asarray(data["context_similarity"]), interpret.cosine_similarity(z), atol=1e-6
    )


def _luminance(rgba) -> float:
    r, g, b = rgba[:3]
    return 0.299 * r + 0.587 * g + 0.114 * b


def test_bcmdp_evaluate_of_a_run_uses_its_own_settings_unless_told_and_says_so(trained, tmp_path, capsys):
    run, trainer = trained
    base = ["evaluate", "--policy", str(run), "--env", "bcmdp/Toy-ZS-v0", "--no-progress"]
    assert cli.main([*base, "--out", str(tmp_path / "own.json")]) == 0
    err = " ".join(capsys.readouterr().err.split())
    assert (
        "no --protocol given: using the run's own evaluation settings (protocol care, episodes per task 1, "
        "max episode steps 50, goals fixed, seed 3; from the 'agents' policy loader), so this scores it on "
        "its training goals"
    ) in err
    assert "Pass --protocol metaworld to score it on new goals" in err
    own = bcmdp.evaluation.load_result(tmp_path / "own.json")
    assert (own["protocol"]["name"], own["protocol"]["goals"], own["seed"]) == ("care", "fixed", 3)
    # the number the trainer reported for its training split, reproduced
    assert own["tasks"] == trainer.evaluations["train"][-1][1]["tasks"]

    argv = [*base, "--protocol", "metaworld", "--episodes", "2", "--out", str(tmp_path / "new.json")]
    assert cli.main(argv) == 0
    assert "run's own" not in capsys.readouterr().err
    new = bcmdp.evaluation.load_result(tmp_path / "new.json")
    assert (new["protocol"]["name"], new["protocol"]["goals"], new["seed"]) == ("metaworld", "resample", 0)
    assert RUN_LOADER.defaults(str(run / "checkpoint.pt"))["seed"] == 3


def test_a_policy_file_scores_exactly_as_its_run_and_holds_no_pickle(trained, tmp_path, monkeypatch, capsys):
    """``python -m agents.export_policy RUN OUT`` writes the actor and what it reads as safetensors; its
    loading unpickles nothing (torch.load and pickle are barred here), and ``bcmdp evaluate --policy
    FILE`` gives the run folder's record, on the run's own settings by default."""
    import pickle

    import torch

    from agents import export_policy
    from agents.policy_file import POLICY_FORMAT, policy_header

    run, trainer = trained
    out = tmp_path / "exported" / "care.safetensors"
    assert export_policy.main([str(run), str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    from safetensors import safe_open

    with safe_open(out, "pt") as f:  # the actor, the network it reads and the trained embedding rows
        keys = set(f.keys())
    nets = {name: getattr(trainer.agent, name).state_dict() for name in ("actor", "actor_encoder")}
    assert keys == {f"{n}.{k}" for n, sd in nets.items() for k in sd} | {"context.embedding_rows"}
    header = policy_header(out)
    assert header["format"] == POLICY_FORMAT and header["step"] == 100 and header["preset"] == "care-toy"
    assert RUN_LOADER.claims(str(out)) and RUN_LOADER.defaults(str(out)) == RUN_LOADER.defaults(str(run))

    def barred(*args, **kwargs):
        raise AssertionError("a policy file must load without unpickling")

    with monkeypatch.context() as m:
        for target, name in ((torch, "load"), (pickle, "load"), (pickle, "loads"), (pickle, "Unpickler")):
            m.setattr(target, name, barred)
        policy = load_run_policy(out)
        for split in ("train", "test"):
            obs = _obs(split)
            np.testing.assert_array_equal(policy(obs), trainer.agent.act(obs, deterministic=True))

    results = {}
    for name, spec in (("file", out), ("run", run)):
        results[name] = tmp_path / f"{name}.json"
        argv = ["evaluate", "--policy", str(spec), "--env", "bcmdp/Toy-ZS-v0", "--split", "test"]
        assert cli.main([*argv, "--no-progress", "--out", str(results[name])]) == 0
    assert "using the run's own evaluation settings" in capsys.readouterr().err
    file_record, run_record = (bcmdp.evaluation.load_result(results[k]) for k in ("file", "run"))
    assert file_record["tasks"] == run_record["tasks"] and file_record["seed"] == run_record["seed"] == 3


def test_an_exported_run_folder_is_evaluable_and_bad_policy_files_are_one_line_errors(trained, tmp_path):
    """A folder without a checkpoint but with its policy file (what ``agents.sweep export`` writes) loads
    as the run; a file that is not a policy, or a truncated one, says so."""
    from agents import export_policy
    from agents.policy_file import POLICY_FILE, PolicyFileError, read_policy_file

    run, trainer = trained
    folder = tmp_path / "records"
    folder.mkdir()
    (folder / "config.json").write_bytes((run / "config.json").read_bytes())
    assert export_policy.main([str(run), str(folder / POLICY_FILE)]) == 0
    assert RUN_LOADER.claims(str(folder))
    obs = _obs("test")
    np.testing.assert_array_equal(load_run_policy(folder)(obs), trainer.agent.act(obs, deterministic=True))

    with pytest.raises(PolicyFileError, match="is not a bcmdp policy file"):
        read_policy_file(run / "checkpoint.pt")
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes((folder / POLICY_FILE).read_bytes()[:-100])
    with pytest.raises(PolicyFileError, match="is damaged"):
        read_policy_file(truncated)
    assert export_policy.main([str(tmp_path / "no-run"), str(tmp_path / "x.safetensors")]) == 2
