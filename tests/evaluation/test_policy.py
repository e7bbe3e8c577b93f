"""bcmdp.evaluation.policy: names, factories, files, loaders and the SB3 adapter as policies."""

from __future__ import annotations

import base64
import io
import json
import pickle
import textwrap
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from bcmdp.envs.toy import oracle_action
from bcmdp.evaluation import (
    PolicyLoadError,
    evaluate,
    register_policy_loader,
    unregister_policy_loader,
    validate_record,
)

TOY_ZS_TEST = ("reach-yellow", "halfway-blue", "mirror-green")

def test_policy_names_module_attribute_factory_file_and_class(tmp_path) -> None:
    plain = evaluate("bcmdp.envs.toy:oracle_action", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=2)
    assert plain.success == 1.0 and plain["policy"] == "bcmdp.envs.toy:oracle_action"
    file = tmp_path / "my_agent.py"
    file.write_text(
        textwrap.dedent(
            """
            import numpy as np
            from bcmdp.envs.toy import oracle_action

            def make(action_space, seed, tasks):
                assert action_space.shape == (2,) and len(tasks) == 3
                return lambda obs: oracle_action(obs)

            class Agent:
                def __init__(self, observation_space):
                    self.keys = sorted(observation_space.spaces)
                    self.resets = 0
                def reset(self, mask):
                    self.resets += 1
                def __call__(self, obs):
                    return np.zeros((len(obs["observation"]), 2))

            agent = Agent.__new__(Agent)
            agent.resets = 0
            agent.keys = []
            """
        )
    )
    factory = evaluate(f"{file}:make", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=2)
    assert factory.success == 1.0
    cls = evaluate(f"{file}:Agent", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=2)
    assert cls.success == 0.0
    obj = evaluate(f"{file}:agent", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=3, method="mine")
    assert obj["method"] == "mine" and obj["policy"] == f"{file}:agent"


def test_unimportable_policies_say_what_to_do(tmp_path) -> None:
    with pytest.raises(PolicyLoadError, match="cannot import 'no_such_module_xyz'"):
        evaluate("no_such_module_xyz:act", "bcmdp/Toy-v0", episodes_per_task=1)
    with pytest.raises(PolicyLoadError, match="did you mean 'oracle_action'"):
        evaluate("bcmdp.envs.toy:oracle_acton", "bcmdp/Toy-v0", episodes_per_task=1)
    with pytest.raises(PolicyLoadError, match="neither a file nor 'module:attribute'"):
        evaluate("my_policy", "bcmdp/Toy-v0", episodes_per_task=1)
    with pytest.raises(PolicyLoadError, match="does not exist"):
        evaluate(str(tmp_path / "missing.zip"), "bcmdp/Toy-v0", episodes_per_task=1)
    bad_zip = tmp_path / "bad.zip"
    bad_zip.write_text("not a zip")
    with pytest.raises(PolicyLoadError, match="not a Stable-Baselines3 model"):
        evaluate(str(bad_zip), "bcmdp/Toy-v0", episodes_per_task=1)
    other = tmp_path / "weights.bin"
    other.write_bytes(b"\0\1")
    with pytest.raises(PolicyLoadError, match="register_policy_loader"):
        evaluate(str(other), "bcmdp/Toy-v0", episodes_per_task=1)


def test_registered_loader_is_used(tmp_path) -> None:
    ckpt = tmp_path / "agent.ckpt"
    ckpt.write_text("oracle")
    seen = []

    def loader(spec, context):
        seen.append((spec, context.env_id, context.tasks))
        return oracle_action

    register_policy_loader(lambda spec: spec.endswith(".ckpt"), loader)
    try:
        result = evaluate(str(ckpt), "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=2)
    finally:
        unregister_policy_loader(loader)
    assert result.success == 1.0
    assert seen == [(str(ckpt), "bcmdp/Toy-ZS-v0", TOY_ZS_TEST)]
    with pytest.raises(PolicyLoadError):
        evaluate(str(ckpt), "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=2)


@pytest.fixture(scope="module")
def sac_toy(tmp_path_factory):
    """A Stable-Baselines3 SAC saved after a few hundred toy steps: ``(model, path)``."""
    import torch
    from stable_baselines3 import SAC

    torch.set_num_threads(1)
    model = SAC(
        "MultiInputPolicy",
        gym.make("bcmdp/Toy-v0"),
        learning_starts=100,
        batch_size=64,
        policy_kwargs={"net_arch": [32, 32]},
        seed=0,
        verbose=0,
        device="cpu",
    )
    model.learn(total_timesteps=300)
    path = tmp_path_factory.mktemp("sb3") / "sac_toy.zip"
    model.save(path)
    return model, path


def test_sb3_adapter_on_a_saved_model(sac_toy) -> None:
    from bcmdp.evaluation import SB3Policy, load_policy
    from bcmdp.evaluation.policy import PolicyContext

    model, path = sac_toy

    result = evaluate(str(path), "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=3, seed=0)
    validate_record(result)
    assert result["policy"] == str(path) and result["overall"]["n_episodes"] == 9
    again = evaluate(str(path), "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=3, seed=0)
    assert again.comparable() == result.comparable()  # deterministic=True

    vec = gym.make_vec("bcmdp/Toy-ZS-v0", split="test")
    obs, _ = vec.reset(seed=0)
    context = PolicyContext(
        vec.single_observation_space, vec.single_action_space, "bcmdp/Toy-ZS-v0", vec.tasks, 0
    )
    policy = load_policy(str(path), context)
    assert isinstance(policy, SB3Policy)
    expect, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(policy(obs), expect, rtol=1e-5, atol=1e-6)
    vec.close()
    # an in-memory model works too
    mem = evaluate(model, "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=3, seed=0)
    np.testing.assert_allclose(
        [t["returns"] for t in mem["tasks"]], [t["returns"] for t in result["tasks"]], atol=1e-4
    )



class _RunsCode:
    """What a crafted model file holds: an object whose unpickling writes a file (any code could run)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (Path(self.marker), "code from the file ran"))


def _craft(src: Path, dst: Path, marker: Path, extra_entry: bool = False, weights: bool = False) -> Path:
    """A copy of an SB3 archive in which every pickled entry of ``data`` (and, with ``weights``, the
    policy weights) would run code when unpickled; ``extra_entry`` adds a pickled entry SB3 does not use."""
    evil = base64.b64encode(pickle.dumps(_RunsCode(marker))).decode()
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for name in zin.namelist():
            content = zin.read(name)
            if name == "data":
                data = json.loads(content)
                for entry in data.values():
                    if isinstance(entry, dict) and ":serialized:" in entry:
                        entry[":serialized:"] = evil
                if extra_entry:
                    data["payload"] = {":type:": "<class 'builtins.object'>", ":serialized:": evil}
                content = json.dumps(data).encode()
            if weights and name == "policy.pth":
                import torch

                buf = io.BytesIO()
                torch.save({"weight": _RunsCode(marker)}, buf)
                content = buf.getvalue()
            zout.writestr(name, content)
    return dst


def test_no_code_runs_from_an_sb3_archive_unless_asked_by_name(sac_toy, tmp_path) -> None:
    model, path = sac_toy
    marker = tmp_path / "ran.txt"
    # every pickled entry of the file would run code; named checkpoint.pt, as a torch file would be
    crafted = _craft(path, tmp_path / "checkpoint.pt", marker)
    record = evaluate(str(crafted), "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=2, seed=0)
    original = evaluate(model, "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=2, seed=0)
    assert not marker.exists()
    # the same model: its weights, the env's spaces, the algorithm's own policy class
    np.testing.assert_allclose(
        [t["returns"] for t in record["tasks"]], [t["returns"] for t in original["tasks"]], atol=1e-4
    )

    extra = _craft(path, tmp_path / "extra.zip", marker, extra_entry=True)
    with pytest.raises(PolicyLoadError, match=r"will not unpickle \(payload .*--trust-pickle"):
        evaluate(str(extra), "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=1)
    bad_weights = _craft(path, tmp_path / "weights.zip", marker, weights=True)
    with pytest.raises(PolicyLoadError, match="its weights could not be loaded"):
        evaluate(str(bad_weights), "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=1)
    assert not marker.exists()

    # asked for by name, SB3's own loader unpickles the file: the crafted objects are live
    with pytest.raises(Exception):  # noqa: B017 - whatever the crafted objects break after running
        evaluate(str(crafted), "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=1, trust_pickle=True)
    assert marker.read_text() == "code from the file ran"


def test_a_crafted_torch_file_with_the_agents_tag_is_refused_without_running(tmp_path) -> None:
    import torch

    from agents.checkpoint import FORMAT

    marker = tmp_path / "ran.txt"
    path = tmp_path / "model.pt"
    torch.save({"format": FORMAT, "format_version": 1, "config": {}, "agent": _RunsCode(marker)}, path)
    with pytest.raises(PolicyLoadError, match="'agents' policy loader failed.*not a readable checkpoint"):
        evaluate(str(path), "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=1)
    assert not marker.exists()


def test_sb3_models_that_do_not_fit_the_env_say_so_before_stepping(sac_toy, tmp_path) -> None:
    _, path = sac_toy
    with pytest.raises(PolicyLoadError, match=r"obs\['observation'\] of size 12 .*Box of shape \(39,\)"):
        evaluate(str(path), "bcmdp/MT1-v0", env_kwargs={"task": "reach"}, episodes_per_task=1)
    with pytest.raises(PolicyLoadError, match=r"missing \['embedding'\].*--env-kwargs"):
        evaluate(str(path), "bcmdp/Toy-v0", episodes_per_task=1, env_kwargs={"context": "task_id"})


def test_ppo_archives_are_recognised(tmp_path) -> None:
    import torch
    from stable_baselines3 import PPO

    from bcmdp.evaluation.policy import sb3_algorithm_of

    torch.set_num_threads(1)
    model = PPO("MultiInputPolicy", gym.make("bcmdp/Toy-v0"), n_steps=16, batch_size=16, device="cpu")
    model.learn(16)
    model.save(tmp_path / "ppo.zip")
    assert sb3_algorithm_of(tmp_path / "ppo.zip") == "stable_baselines3:PPO"
    record = evaluate(str(tmp_path / "ppo.zip"), "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=1)
    direct = evaluate(model, "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=1)
    np.testing.assert_allclose(
        [t["returns"] for t in record["tasks"]], [t["returns"] for t in direct["tasks"]], atol=1e-4
    )
