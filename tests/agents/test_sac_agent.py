"""Multi-task SAC and CARE agents: shapes from spaces, per-task temperature, checkpoints, determinism."""

from __future__ import annotations

import io

import gymnasium as gym
import numpy as np
import pytest
import torch

import bcmdp  # noqa: F401
from agents import PRESETS, make_agent
from agents.common import ReplayBuffer, field_docs
from agents.registry import get_config
from agents.sac.agent import metric_floats
from agents.sac.config import SACConfig

SMALL = {"hidden_dim": 32, "hidden_layers": 2, "batch_per_task": 8}
TOY = [name for name in PRESETS if name.endswith("-toy") and name != "care-manual-toy"]
"""One toy preset per method family: every method of the registry (care-manual-toy maps the toy suite's
12 tasks, not these 4: tests/agents/test_methods.py runs it on the toy)."""
NAMES = [
    *TOY,
    "care-mt10",
    "care-mlp-critic-mt10",
    "care-mtrl-mt10",
    "sac-te-mt10",
    "pcgrad-mt10",
    "soft-mod-mt10",
]


def small_agent(name, spaces_, seed=0, **changes):
    return make_agent(name, *spaces_, device="cpu", seed=seed, **{**SMALL, **changes})


@pytest.mark.parametrize("name", NAMES)
def test_shapes_from_spaces(name, small_spaces, make_obs) -> None:
    agent = small_agent(name, small_spaces)
    obs = make_obs(np.random.default_rng(0), [0, 1, 2, 3, 3])
    for det in (True, False):
        a = agent.act(obs, deterministic=det)
        assert a.shape == (5, 2) and a.dtype == np.float32
        assert np.all(np.abs(a) <= 1.0)
    assert agent.spec.n_tasks == 4 and agent.spec.state_dim == 6 and agent.spec.embedding_dim == 8


def test_shapes_from_a_real_vector_env() -> None:
    envs = gym.make_vec("bcmdp/Toy-v0")
    for spaces_ in (
        (envs.single_observation_space, envs.single_action_space),
        (envs.observation_space, envs.action_space),
    ):
        agent = small_agent("care-toy", spaces_)
        obs, _ = envs.reset(seed=0)
        assert agent.act(obs).shape == envs.action_space.shape
    envs.close()


def test_action_bounds_are_respected(make_obs) -> None:
    from gymnasium import spaces

    obs_space = spaces.Dict(
        {
            "observation": spaces.Box(-1, 1, (6,)),
            "task_id": spaces.Discrete(4),
            "embedding": spaces.Box(-1, 1, (8,)),
        }
    )
    agent = make_agent(
        "sac-toy",
        obs_space,
        spaces.Box(np.array([0.0, -3.0], np.float32), np.array([2.0, 1.0], np.float32)),
        device="cpu",
        **SMALL,
    )
    a = agent.act(make_obs(np.random.default_rng(0), np.zeros(200, int)), deterministic=False)
    assert a.shape == (200, 2) and (a[:, 0] >= 0).all() and (a[:, 0] <= 2).all() and (a[:, 1] >= -3).all()


@pytest.mark.parametrize("name", TOY)
def test_per_task_temperature_moves_only_for_tasks_in_the_batch(name, small_spaces, fill) -> None:
    agent = small_agent(name, small_spaces)
    buf = ReplayBuffer(*small_spaces, capacity=400)
    fill(buf, np.random.default_rng(0), 10, tasks=[0, 2])
    before = agent.temperatures().copy()
    for _ in range(3):
        agent.update(buf.sample(np.random.default_rng(1), 8))
    after = agent.temperatures()
    assert np.all(after[[0, 2]] != before[[0, 2]])
    np.testing.assert_array_equal(after[[1, 3]], before[[1, 3]])


def test_temperatures_differ_per_task(small_spaces, fill) -> None:
    """Tasks whose batches differ end with different temperatures (one alpha per task, not shared)."""
    agent = small_agent("sac-toy", small_spaces)
    buf = ReplayBuffer(*small_spaces, capacity=400)
    fill(buf, np.random.default_rng(0), 10)
    for i in range(20):
        agent.update(buf.sample(np.random.default_rng(i), 8))
    assert len(set(agent.log_alpha.detach().tolist())) > 1


def _trained(name, small_spaces, fill):
    """An agent after 3 updates (seed 3) and the buffer they were sampled from."""
    buf = ReplayBuffer(*small_spaces, capacity=400)
    fill(buf, np.random.default_rng(0), 20)
    agent = small_agent(name, small_spaces, seed=3)
    for i in range(3):
        agent.update(buf.sample(np.random.default_rng(i), 8))
    return agent, buf


def _reloaded(state, name, small_spaces):
    """A fresh agent of another seed that loads ``state`` through a torch.save file."""
    blob = io.BytesIO()
    torch.save(state, blob)
    blob.seek(0)
    agent = small_agent(name, small_spaces, seed=99)  # different init: everything must come from the file
    agent.load_state_dict(torch.load(blob, weights_only=True))
    return agent


@pytest.mark.parametrize("name", NAMES)
def test_save_load_round_trip_gives_identical_actions_and_next_update(
    name, small_spaces, fill, make_obs
) -> None:
    a, buf = _trained(name, small_spaces, fill)
    b = _reloaded(a.state_dict(), name, small_spaces)
    obs = make_obs(np.random.default_rng(7), [0, 1, 2, 3])
    np.testing.assert_array_equal(a.act(obs, True), b.act(obs, True))
    np.testing.assert_array_equal(a.act(obs, False), b.act(obs, False))  # same noise stream
    batch = buf.sample(np.random.default_rng(8), 8)
    assert a.update(batch) == b.update(batch)
    for (k, pa), pb in zip(a.nets.state_dict().items(), b.nets.state_dict().values()):
        torch.testing.assert_close(pa, pb, rtol=0, atol=0, msg=k)
    assert a.num_updates == b.num_updates == 4


@pytest.mark.parametrize("name", ["sac-toy", "care-toy"])
def test_a_checkpoint_of_the_foreach_adam_kernel_loads_and_continues_fused(name, small_spaces, fill) -> None:
    """Checkpoints written before the fused Adam kernel carry ``foreach=True`` in their param groups (the
    state tensors are the same): the agent loads them, keeps its own kernel and continues as the agent
    that saved them."""
    a, buf = _trained(name, small_spaces, fill)
    state = a.state_dict()
    for opt in state["optimizers"].values():
        for group in opt["param_groups"]:
            group["fused"], group["foreach"] = None, True  # as bcmdp saved them before
    b = _reloaded(state, name, small_spaces)
    groups = [g for o in b.optimizers.values() for g in o.param_groups]
    assert all(g["fused"] and not g["foreach"] for g in groups)
    batch = buf.sample(np.random.default_rng(8), 8)
    assert metric_floats(a.update(batch)) == metric_floats(b.update(batch))
    for (k, pa), pb in zip(a.nets.state_dict().items(), b.nets.state_dict().values()):
        torch.testing.assert_close(pa, pb, rtol=0, atol=0, msg=k)


def test_update_metrics_are_device_tensors_read_once(small_spaces, fill) -> None:
    buf = ReplayBuffer(*small_spaces, capacity=400)
    fill(buf, np.random.default_rng(0), 20)
    metrics = small_agent("care-toy", small_spaces).update(buf.sample(np.random.default_rng(1), 8))
    assert {"critic_loss", "q_mean", "target_q", "actor_loss", "alpha_loss", "entropy"} <= set(metrics)
    assert all(v.dim() == 0 and v.dtype == torch.float32 and not v.requires_grad for v in metrics.values())
    floats = metric_floats(metrics)
    assert floats == {k: float(v) for k, v in metrics.items()} and all(map(np.isfinite, floats.values()))


@pytest.mark.parametrize(
    ("name", "bf16"),
    [*((n, False) for n in TOY), ("sac-toy", True), ("care-toy", True), ("pcgrad-toy", True)],
)
def test_same_seed_is_deterministic_and_seeds_differ(name, bf16, small_spaces, fill, make_obs) -> None:
    def run(seed):
        buf = ReplayBuffer(*small_spaces, capacity=400)
        fill(buf, np.random.default_rng(0), 20)
        agent = small_agent(name, small_spaces, seed=seed, bf16=bf16)
        metrics = [agent.update(buf.sample(np.random.default_rng(i), 8)) for i in range(4)]
        return metrics, agent.act(make_obs(np.random.default_rng(1), [0, 1, 2, 3]), False)

    m1, a1 = run(0)
    m2, a2 = run(0)
    m3, a3 = run(1)
    assert m1 == m2
    np.testing.assert_array_equal(a1, a2)
    assert m1 != m3 and not np.array_equal(a1, a3)


def test_presets_and_errors(small_spaces) -> None:
    assert {"sac-mt10", "care-mt10", "care-mt50"} <= set(PRESETS)
    assert PRESETS["care-mt10"].n_experts == 6 and PRESETS["care-mt50"].n_experts == 10
    cfg = PRESETS["care-mt10"]
    assert (cfg.hidden_dim, cfg.hidden_layers, cfg.batch_per_task, cfg.init_steps) == (400, 3, 128, 1500)
    assert (cfg.actor_lr, cfg.critic_lr, cfg.discount, cfg.tau, cfg.reward_scale) == (
        3e-4,
        3e-4,
        0.99,
        0.005,
        1.0,
    )
    assert (cfg.context_hidden, cfg.context_dim, cfg.attention, cfg.detach_attention_input) == (
        50,
        50,
        "dot",
        True,
    )
    with pytest.raises(KeyError, match="care-mt10"):
        get_config("care-mt1O")
    with pytest.raises(ValueError, match="context_dim"):
        cfg.replace(encoder_dim=20)
    with pytest.raises(ValueError, match="top_k"):
        cfg.replace(top_k=7)
    with pytest.raises(ValueError, match="share_encoders"):
        cfg.replace(share_encoders=False, context_losses=("critic",))
    assert type(cfg).from_dict(cfg.to_dict()) == cfg
    docs = field_docs(type(cfg))
    assert "n_experts" in docs and "batch_per_task" in docs and all(docs.values())


def test_care_needs_an_embedding() -> None:
    from gymnasium import spaces

    obs_space = spaces.Dict({"observation": spaces.Box(-1, 1, (6,)), "task_id": spaces.Discrete(4)})
    with pytest.raises(ValueError, match="embedding"):
        make_agent("care-toy", obs_space, spaces.Box(-1, 1, (2,)), device="cpu")
    make_agent("sac-toy", obs_space, spaces.Box(-1, 1, (2,)), device="cpu", **SMALL)  # SAC does not


@pytest.mark.slow
def test_compiled_networks_give_the_eager_numbers_deterministically(small_spaces, fill, make_obs) -> None:
    """``compile_mode="default"`` (minutes of compiling on a busy 2-core machine): the same updates as
    eager up to rounding, identical between two compiled agents of one seed, and checkpoints that an
    eager agent loads (the state_dict keys are the modules' own)."""
    buf = ReplayBuffer(*small_spaces, capacity=400)
    fill(buf, np.random.default_rng(0), 20)
    agents = [small_agent("care-toy", small_spaces, compile_mode=m) for m in ("default", "default", None)]
    for i in range(3):
        batch = buf.sample(np.random.default_rng(i), 8)
        first, second, eager = (metric_floats(a.update(batch)) for a in agents)
        assert first == second
        assert first.keys() == eager.keys()
        np.testing.assert_allclose(list(first.values()), list(eager.values()), rtol=1e-4, atol=1e-5)
    reloaded = small_agent("care-toy", small_spaces, seed=9)
    reloaded.load_state_dict(agents[0].state_dict())
    obs = make_obs(np.random.default_rng(2), [0, 1, 2, 3])
    np.testing.assert_allclose(reloaded.act(obs, True), agents[0].act(obs, True), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="compile_mode"):
        SACConfig(compile_mode="fast")
