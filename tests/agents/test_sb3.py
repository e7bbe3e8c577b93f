"""CARE's encoder inside Stable-Baselines3 (agents.sb3.CAREExtractor): SB3's SAC builds and trains with
it on bcmdp's Dict observation, single env and SB3's vector env, and learns the toy above random."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env

import bcmdp  # noqa: F401  (registers the ids)
from agents.care import CAREEncoder
from agents.sb3 import ENCODER_FIELDS, CAREExtractor
from bcmdp.evaluation import evaluate

ENCODER = {"n_experts": 4, "mixture_mlp": False}
TOY_SAC = {  # the care-toy preset's SAC settings, in SB3's names (see agents.registry._TOY)
    "learning_starts": 100,
    "batch_size": 256,
    "gamma": 0.5,
    "tau": 0.02,
    "learning_rate": 3e-3,
    "ent_coef": "auto_0.01",
}


def care_sac(env, seed: int = 0, share: bool = False, **changes) -> SAC:
    kwargs = {
        "features_extractor_class": CAREExtractor,
        "features_extractor_kwargs": ENCODER,
        "share_features_extractor": share,
        "net_arch": [256, 256],
    }
    return SAC("MultiInputPolicy", env, seed=seed, verbose=0, policy_kwargs=kwargs, **{**TOY_SAC, **changes})


def _care_params(extractor: CAREExtractor) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in extractor.care.named_parameters()}


@pytest.mark.parametrize("share", [False, True])
def test_sac_trains_the_care_encoder_on_a_single_bcmdp_env(share):
    model = care_sac(gym.make("bcmdp/Toy-v0"), share=share, learning_starts=20, batch_size=32)
    actor_x, critic_x = model.actor.features_extractor, model.critic.features_extractor
    assert isinstance(actor_x, CAREExtractor) and isinstance(actor_x.care, CAREEncoder)
    assert actor_x.features_dim == 50 + 50  # z = z_enc :: z_context
    assert actor_x.care.experts.layers[0].n == 4
    assert (actor_x is critic_x) is share  # SB3's share_features_extractor decides
    assert model.critic_target.features_extractor is not critic_x
    before = _care_params(actor_x), _care_params(critic_x)
    model.learn(60)
    for extractor, old in zip((actor_x, critic_x), before):
        moved = [k for k, v in extractor.care.named_parameters() if not torch.equal(v, old[k])]
        assert "context.0.weight" in moved and "experts.layers.0.weight" in moved

    action, _ = model.predict(gym.make("bcmdp/Toy-v0").reset(seed=1)[0], deterministic=True)
    assert action.shape == (2,)


def test_sac_trains_on_sb3s_vector_env_over_bcmdp():
    envs = make_vec_env("bcmdp/Toy-v0", n_envs=2, seed=0)
    model = care_sac(envs, learning_starts=20, batch_size=32)
    model.learn(60)
    assert model.num_timesteps == 60 and model.replay_buffer.size() == 30  # 30 steps of 2 envs
    attention = model.actor.features_extractor.care.attention_weights(np.eye(12, 384, dtype=np.float32))
    assert attention.shape == (12, 4)
    np.testing.assert_allclose(attention.sum(1), 1.0, rtol=1e-5)


def test_extractor_reads_the_state_and_embedding_but_not_the_task_id():
    env = gym.make("bcmdp/Toy-v0")
    extractor = CAREExtractor(env.observation_space, **ENCODER)
    obs = {
        "observation": torch.randn(3, 12),
        "embedding": torch.randn(3, 384),
        "task_id": torch.eye(12)[:3],  # SB3 one-hot encodes the Discrete key
    }
    z = extractor(obs)
    assert z.shape == (3, 100)
    other_task = {**obs, "task_id": torch.eye(12)[3:6]}
    assert torch.equal(extractor(other_task), z)
    other_context = {**obs, "embedding": torch.randn(3, 384)}
    assert not torch.equal(extractor(other_context)[:, 50:], z[:, 50:])


def test_extractor_refuses_non_encoder_fields_and_observations_without_embedding():
    env = gym.make("bcmdp/Toy-v0")
    with pytest.raises(ValueError, match="share_features_extractor"):
        CAREExtractor(env.observation_space, actor_lr=1e-3)
    with pytest.raises(ValueError, match="dot attention needs encoder_dim == context_dim"):
        CAREExtractor(env.observation_space, encoder_dim=32)
    no_embedding = gym.make("bcmdp/Toy-v0", context=("task_id",))
    with pytest.raises(ValueError, match="'embedding' context key"):
        CAREExtractor(no_embedding.observation_space)
    assert "n_experts" in ENCODER_FIELDS and "actor_lr" not in ENCODER_FIELDS


@pytest.mark.slow
def test_sac_with_care_learns_the_toy_above_random():
    """3,000 steps of SB3's SAC with CAREExtractor on bcmdp/Toy-v0 (one env, the task changing every
    episode), evaluated like any bcmdp policy beside the random policy on the same seeds (about 3
    minutes on one free core; docs/sb3.md has the figures)."""
    torch.set_num_threads(1)
    model = care_sac(gym.make("bcmdp/Toy-v0"), seed=0)
    model.learn(3_000)
    care = [evaluate(model, "bcmdp/Toy-v0", seed=s, episodes_per_task=5) for s in (0, 1)]
    rand = [evaluate("random", "bcmdp/Toy-v0", seed=s, episodes_per_task=5) for s in (0, 1)]
    care_return = np.mean([r["overall"]["mean_return"] for r in care])
    random_return = np.mean([r["overall"]["mean_return"] for r in rand])
    for name, records in (("SAC + CAREExtractor", care), ("random", rand)):
        cells = [
            f"seed {r['seed']}: return {r['overall']['mean_return']:.1f}, success {r.success:.3f}"
            for r in records
        ]
        print(f"{name}: " + "; ".join(cells))  # pytest -s shows the figures
    assert care_return > random_return + 8, (care_return, random_return)
    assert np.mean([r.success for r in care]) > np.mean([r.success for r in rand])
