"""bcmdp.evaluation.policy: names, factories, files, loaders and the SB3 adapter as policies."""

from __future__ import annotations

import textwrap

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


def test_sb3_adapter_on_a_saved_model(tmp_path) -> None:
    from stable_baselines3 import SAC

    from bcmdp.evaluation import SB3Policy, load_policy
    from bcmdp.evaluation.policy import PolicyContext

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
    path = tmp_path / "sac_toy.zip"
    model.save(path)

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

