"""The switches that select the paper's or the released code's side of each difference
(docs/fidelity.md): log-std bounding, initialisation, target-encoder rate, CARE's context encoder and
attention head, the actor's untrained attention, the target's online context encoder, and the care-mtrl
presets that set them all."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from agents import PRESETS, make_agent
from agents.care.encoders import ActorAttention
from agents.common import EnsembleLinear, ReplayBuffer, init_weights
from agents.registry import config_from_dict
from agents.sac.config import SACConfig
from agents.sac.losses import squashed_gaussian
from agents.sac.networks import bound_log_std

RECORDS = Path(__file__).resolve().parents[2] / "docs" / "results" / "sweep-mt10" / "MT10-v0"

SMALL = {"hidden_dim": 32, "hidden_layers": 2, "batch_per_task": 8}


def test_log_std_bounding_clamp_and_tanh() -> None:
    x = torch.tensor([-100.0, -1.0, 0.0, 1.0, 100.0])
    clamp = bound_log_std(x, SACConfig())
    torch.testing.assert_close(clamp, torch.tensor([-20.0, -1.0, 0.0, 1.0, 2.0]))
    tanh = bound_log_std(x, SACConfig(log_std_bounding="tanh"))
    torch.testing.assert_close(tanh, -20.0 + 11.0 * (torch.tanh(x) + 1.0))
    assert tanh[2].item() == pytest.approx(-9.0)  # a zero output sits mid-range, not at std 1
    assert (tanh >= -20).all() and (tanh <= 2).all()
    with pytest.raises(ValueError, match="log_std_bounding"):
        SACConfig(log_std_bounding="clip")


def test_squash_log_det_exact_and_floored() -> None:
    mean = torch.tensor([[0.0, 0.5], [3.0, -4.0], [8.0, -12.0], [30.0, -60.0]])
    log_std, noise = torch.zeros_like(mean), torch.zeros_like(mean)
    log_normal = -0.5 * np.log(2 * np.pi) * 2  # two action dimensions at noise 0, std 1
    a, exact = squashed_gaussian(mean, log_std, noise)
    a2, floored = squashed_gaussian(mean, log_std, noise, "floored")
    assert torch.equal(a, a2) and torch.equal(a, torch.tanh(mean))
    u = mean.double().abs()  # log(1 - tanh(u)^2) = log(sech(u)^2) = -2 (|u| + log(1 + e^-2|u|) - log 2)
    true = log_normal + (2 * (u + torch.log1p(torch.exp(-2 * u)) - np.log(2))).sum(-1)
    torch.testing.assert_close(exact.double(), true, rtol=1e-5, atol=1e-4)
    # the released formula, as mtrl's _squash writes it, on the float32 action
    released = log_normal - torch.log(torch.relu(1 - a.pow(2)) + 1e-6).sum(-1)
    torch.testing.assert_close(floored, released)
    torch.testing.assert_close(floored[:2].double(), true[:2], rtol=1e-3, atol=1e-3)  # unsaturated: equal
    # saturated: the released term stops at -log(1e-6) = 13.8 per dimension, the exact one grows ~2|u|
    assert floored[3].item() == pytest.approx(log_normal + 2 * 13.8155, abs=1e-3)
    assert exact[3].item() > 170.0
    assert PRESETS["care-mtrl-mt10"].squash_log_det == "floored"
    assert PRESETS["care-mt10"].squash_log_det == "exact"
    with pytest.raises(ValueError, match="squash_log_det"):
        SACConfig(squash_log_det="clipped")


def test_init_schemes_orthogonal_and_xavier_are_what_they_say() -> None:
    net = nn.Sequential(nn.Linear(20, 40), nn.ReLU(), nn.Linear(40, 30))
    ens = EnsembleLinear(3, 20, 40)
    init_weights(nn.ModuleList([net, ens]), "orthogonal", torch.Generator().manual_seed(0))
    w = net[0].weight.detach()  # (40, 20): orthonormal columns
    torch.testing.assert_close(w.T @ w, torch.eye(20), atol=1e-5, rtol=0)
    m = ens.weight[1].detach()  # (in 20, out 40), initialised on its (out, in) view like nn.Linear
    torch.testing.assert_close(m @ m.T, torch.eye(20), atol=1e-5, rtol=0)
    init_weights(nn.ModuleList([net, ens]), "xavier_uniform", torch.Generator().manual_seed(0))
    bound = (6.0 / (20 + 40)) ** 0.5
    for weight in (net[0].weight, ens.weight):
        assert weight.abs().max() <= bound and weight.abs().max() > 0.9 * bound
        assert weight.std().item() == pytest.approx(bound / 3**0.5, rel=0.15)  # uniform(-b, b)
    assert all(torch.count_nonzero(m.bias) == 0 for m in (net[0], net[2], ens))
    with pytest.raises(ValueError, match="init"):
        SACConfig(init="kaiming")


def test_encoder_tau_sets_the_target_encoders_rate_apart_from_the_critics(small_spaces, fill) -> None:
    agent = make_agent("care-toy", *small_spaces, device="cpu", seed=0, encoder_tau=0.5, **SMALL)
    buf = ReplayBuffer(*small_spaces, 4000)
    fill(buf, np.random.default_rng(0), 20)
    before = {k: v.clone() for k, v in agent.encoder_target.state_dict().items()}
    critic_before = {k: v.clone() for k, v in agent.critic_target.state_dict().items()}
    agent.update(buf.sample(np.random.default_rng(1), 8))
    online, critic = agent.encoder.state_dict(), agent.critic.state_dict()
    for k, v in agent.encoder_target.state_dict().items():
        torch.testing.assert_close(v, before[k] + 0.5 * (online[k] - before[k]))
    for k, v in agent.critic_target.state_dict().items():
        torch.testing.assert_close(v, critic_before[k] + 0.02 * (critic[k] - critic_before[k]))


def test_care_mtrl_builds_the_released_codes_encoder(small_spaces) -> None:
    cfg = PRESETS["care-mtrl-mt10"]
    assert (cfg.n_experts, cfg.attention) == (4, "mlp")
    assert (cfg.mixture_mlp, cfg.detach_attention_input) == (False, False)
    assert (cfg.context_losses, cfg.encoder_losses) == (("critic",), ("critic",))
    assert (cfg.encoder_tau, cfg.init, cfg.log_std_bounding) == (0.05, "xavier_uniform", "tanh")
    assert (cfg.actor_attention, cfg.target_context) == ("untrained", "online")
    assert PRESETS["care-mtrl-mt50"].n_experts == 10
    agent = make_agent(cfg, *small_spaces, device="cpu", seed=0, **SMALL)
    enc = agent.encoder
    prep = [type(m).__name__ for m in enc.context_input]
    assert prep == ["ReLU", "Linear", "ReLU", "Linear", "ReLU"]
    assert [m.out_features for m in enc.context_input if isinstance(m, nn.Linear)] == [100, 50]
    linears = lambda seq: [m for m in seq if isinstance(m, nn.Linear)]  # noqa: E731
    assert [(m.in_features, m.out_features) for m in linears(enc.context)] == [(50, 50)] * 3
    shapes = [(m.in_features, m.out_features) for m in linears(enc.attention_mlp)]
    assert shapes == [(50, 50), (50, 50), (50, 4)]
    assert isinstance(enc.mixture, nn.Identity)
    # the attention depends on the context only, and its gradient reaches the context encoder
    table = np.random.default_rng(0).normal(size=(4, 8)).astype(np.float32)
    states = np.random.default_rng(1).normal(size=(4, 3, 6))
    w = enc.attention_weights(table, states)
    np.testing.assert_allclose(w, enc.attention_weights(table, states * 5), rtol=1e-6)
    obs = {"observation": torch.randn(4, 6), "embedding": torch.as_tensor(table)}
    enc.parts(obs)["z_enc"].sum().backward()
    assert enc.context[0].weight.grad is not None and enc.context[0].weight.grad.abs().sum() > 0


def _states(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def test_untrained_actor_attention_is_the_actors_own_and_no_update_changes_it(small_spaces, fill) -> None:
    """``actor_attention="untrained"`` (the released code): the actor weights the critic's experts by an
    attention MLP of its own that no loss trains, while the critic's attention, experts and context
    encoder learn; ``"shared"`` (bcmdp): the actor reads the one, trained attention."""
    cfg = PRESETS["care-mtrl-mt10"].replace(**SMALL)
    agent = make_agent(cfg, *small_spaces, device="cpu", seed=0)
    view, enc = agent.actor_encoder, agent.encoder
    assert isinstance(view, ActorAttention) and view.attention_mlp is not enc.attention_mlp
    assert {id(p) for p in view.parameters()} == {id(p) for p in view.attention_mlp.parameters()}
    in_optimisers = {id(p) for o in agent.optimizers.values() for g in o.param_groups for p in g["params"]}
    assert not in_optimisers & {id(p) for p in view.parameters()}
    buf = ReplayBuffer(*small_spaces, 4000)
    fill(buf, np.random.default_rng(0), 20)
    actor_attention, critic_attention = _states(view.attention_mlp), _states(enc.attention_mlp)
    experts, context = _states(enc.experts), _states(enc.context)
    for seed in range(5):
        agent.update(buf.sample(np.random.default_rng(seed), 8))
    for k, v in view.attention_mlp.state_dict().items():
        torch.testing.assert_close(v, actor_attention[k], rtol=0, atol=0)  # bit for bit its initial value
    learnt = ((critic_attention, enc.attention_mlp), (experts, enc.experts), (context, enc.context))
    for before, module in learnt:
        assert any(not torch.equal(v, before[k]) for k, v in module.state_dict().items())
    # the actor's z: the shared experts and context (as they are now) under its own attention
    obs = agent.obs_to_tensors(buf.sample(np.random.default_rng(9), 2).obs)
    z_actor, z_critic = view(obs), enc(obs)
    torch.testing.assert_close(z_actor, enc.parts(obs, view.attention_mlp)["z"])
    context_cols = slice(cfg.encoder_dim, None)
    torch.testing.assert_close(z_actor[:, context_cols], z_critic[:, context_cols])
    assert not torch.allclose(z_actor[:, : cfg.encoder_dim], z_critic[:, : cfg.encoder_dim])
    assert not z_actor.requires_grad
    # the former behaviour: the actor reads the shared encoder
    shared = make_agent(cfg.replace(actor_attention="shared"), *small_spaces, device="cpu", seed=0)
    assert shared.actor_encoder is shared.encoder
    with pytest.raises(ValueError, match="set encoder_losses and context_losses"):
        cfg.replace(encoder_losses=("actor", "critic"))
    with pytest.raises(ValueError, match="needs attention='mlp'"):
        PRESETS["care-mt10"].replace(actor_attention="untrained")


def test_target_context_online_reads_the_online_context_encoder(small_spaces, fill) -> None:
    """``target_context="online"`` (the released code): the target encoder's context encoder is the online
    one, so the target reads the online z_context, while its experts and attention stay Polyak copies at
    ``encoder_tau``; ``"copy"`` (bcmdp): a Polyak copy of the context encoder too."""
    cfg = PRESETS["care-mtrl-mt10"].replace(**SMALL, encoder_tau=0.5)
    agent = make_agent(cfg, *small_spaces, device="cpu", seed=0)
    enc, target = agent.encoder, agent.encoder_target
    assert target.context is enc.context and target.context_input is enc.context_input
    assert target.experts is not enc.experts and target.attention_mlp is not enc.attention_mlp
    assert all(p.requires_grad for p in enc.parameters())  # sharing froze nothing of the online encoder
    buf = ReplayBuffer(*small_spaces, 4000)
    fill(buf, np.random.default_rng(0), 20)
    agent.update(buf.sample(np.random.default_rng(1), 8))  # targets and online apart from here on
    before = _states(target)
    agent.update(buf.sample(np.random.default_rng(2), 8))
    online = enc.state_dict()
    for k, v in target.state_dict().items():
        own = k.startswith(("experts.", "attention_mlp."))
        expected = before[k] + 0.5 * (online[k] - before[k]) if own else online[k]
        torch.testing.assert_close(v, expected)
    obs = agent.obs_to_tensors(buf.sample(np.random.default_rng(3), 2).next_obs)
    with torch.no_grad():
        torch.testing.assert_close(target.parts(obs)["z_context"], enc.parts(obs)["z_context"])
        assert not torch.allclose(target.parts(obs)["z_enc"], enc.parts(obs)["z_enc"])
    # the former behaviour: the whole encoder has a target copy, the context encoder included
    copied = make_agent(cfg.replace(target_context="copy"), *small_spaces, device="cpu", seed=0)
    assert copied.encoder_target.context is not copied.encoder.context
    assert len(copied._encoder_pairs[0]) == len(list(copied.encoder.parameters()))


def test_care_mtrl_configs_from_before_the_switches_load_as_they_ran(small_spaces) -> None:
    """A care-mtrl run's config.json written before ``actor_attention``, ``target_context`` and
    ``squash_log_det`` existed (the committed MT10 records) reads back with bcmdp's behaviour, which is
    what it ran, not the preset's new released-code side."""
    saved = json.loads((RECORDS / "care-mtrl-mt10" / "paper" / "100k" / "s0" / "config.json").read_text())
    assert not {"actor_attention", "target_context", "squash_log_det"} & set(saved["agent"])
    old = config_from_dict(saved["agent"])
    assert (old.actor_attention, old.target_context, old.squash_log_det) == ("shared", "copy", "exact")
    former = PRESETS["care-mtrl-mt10"].replace(
        actor_attention="shared", target_context="copy", squash_log_det="exact"
    )
    assert old == former.replace(num_threads=1)  # its one --set
    agent = make_agent(old.replace(**SMALL), *small_spaces, device="cpu", seed=0)
    assert agent.actor_encoder is agent.encoder and agent.encoder_target.context is not agent.encoder.context


def test_batch_sampling_per_task_or_uniform_over_the_buffer(small_spaces, fill) -> None:
    buf = ReplayBuffer(*small_spaces, 4000)
    rng = np.random.default_rng(0)
    fill(buf, rng, 300, tasks=[0, 1])  # tasks 0 and 1: 300 transitions each
    fill(buf, rng, 900, tasks=[2])  # task 2: 900, task 3: none
    strat = buf.sample(np.random.default_rng(1), 50).task_id.numpy()
    assert np.bincount(strat, minlength=4).tolist() == [50, 50, 50, 0]
    draws = [buf.sample(np.random.default_rng(s), 50, stratified=False).task_id.numpy() for s in range(40)]
    uni = np.concatenate(draws)
    share = np.bincount(uni, minlength=4) / uni.size
    np.testing.assert_allclose(share, [0.2, 0.2, 0.6, 0.0], atol=0.02)  # in proportion to what is stored
    with pytest.raises(ValueError, match="batch_sampling"):
        SACConfig(batch_sampling="stratified")


def test_warmup_update_burst_makes_init_steps_updates_when_learning_starts(tmp_path) -> None:
    from agents.trainer import TrainConfig, Trainer

    counts: dict[int, int] = {}

    def on_update(step: int, metrics: dict[str, float]) -> None:
        counts[step] = counts.get(step, 0) + 1

    overrides = ("hidden_dim=16", "hidden_layers=1", "batch_per_task=4", "init_steps=30", "n_experts=2")
    for burst in (False, True):
        counts.clear()
        cfg = TrainConfig(
            env_id="bcmdp/Toy-v0", agent="care-toy", steps_per_task=50, eval_every=0, eval_episodes=1,
            run_dir=str(tmp_path / str(burst)), interpret=False, tensorboard=False, progress=False,
            agent_overrides=(*overrides, f"warmup_update_burst={str(burst).lower()}"),
        )  # fmt: skip
        trainer = Trainer(cfg, quiet=True, on_update=on_update)
        trainer.run()
        trainer.close()
        assert min(counts) == 30 and counts[31] == 1
        assert counts[30] == (30 if burst else 1)
