"""CARE's encoder: attention weights, the stop-gradient, hard top-k, and which losses train what."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents import make_agent
from agents.care import CAREConfig, CAREEncoder, attention_weights
from agents.common import ReplayBuffer, obs_spec

SMALL = {"hidden_dim": 32, "hidden_layers": 2, "batch_per_task": 8}


def encoder(small_spaces, **changes) -> CAREEncoder:
    return CAREEncoder(obs_spec(*small_spaces), CAREConfig(n_experts=4, **changes))


def tensors(make_obs, tasks, seed=0):
    o = make_obs(np.random.default_rng(seed), tasks)
    return {
        "observation": torch.tensor(o["observation"], dtype=torch.float32),
        "task_id": torch.tensor(o["task_id"]),
        "embedding": torch.tensor(o["embedding"]),
    }


@pytest.mark.parametrize("attention", ["dot", "mlp"])
@pytest.mark.parametrize("top_k", [None, 2])
def test_weights_sum_to_one_and_respond_to_context(attention, top_k, small_spaces, make_obs) -> None:
    enc = encoder(small_spaces, attention=attention, top_k=top_k)
    obs = tensors(make_obs, [0, 1, 2, 3] * 4)
    w = enc.parts(obs)["weights"]
    assert w.shape == (16, 4)
    torch.testing.assert_close(w.sum(-1), torch.ones(16))
    assert (w >= 0).all()
    if top_k is not None:
        assert ((w > 0).sum(-1) == top_k).all()
    # the same states under another task's context get other weights
    other = dict(obs, embedding=obs["embedding"].roll(1, dims=0))
    assert not torch.allclose(w, enc.parts(other)["weights"])


def test_top_k_renormalises_the_kept_weights() -> None:
    logits = torch.log(torch.tensor([[0.1, 0.2, 0.3, 0.4]]))
    w = attention_weights(logits, top_k=2)
    torch.testing.assert_close(w, torch.tensor([[0.0, 0.0, 3 / 7, 4 / 7]]))
    torch.testing.assert_close(attention_weights(logits, None), torch.tensor([[0.1, 0.2, 0.3, 0.4]]))


@pytest.mark.parametrize("attention", ["dot", "mlp"])
def test_no_gradient_reaches_the_context_through_the_attention(attention, small_spaces, make_obs) -> None:
    """A loss on z_enc alone (the attention-weighted mixture) gives the context encoder zero gradient
    when the attention input is detached (the paper), and a non-zero one when it is not."""
    for detach in (True, False):
        enc = encoder(small_spaces, attention=attention, detach_attention_input=detach)
        parts = enc.parts(tensors(make_obs, [0, 1, 2, 3] * 2))
        (parts["z_enc"] ** 2).sum().backward()
        grads = [p.grad for p in enc.context.parameters()]
        reached = any(g is not None and g.abs().sum() > 0 for g in grads)
        assert reached is (not detach)
        # the experts are trained through the mixture either way
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in enc.experts.parameters())


def test_context_is_trained_through_the_concatenation(small_spaces, make_obs) -> None:
    enc = encoder(small_spaces)
    parts = enc.parts(tensors(make_obs, [0, 1, 2, 3]))
    parts["z"].sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in enc.context.parameters())


def params(module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def changed(before, module) -> bool:
    return any(not torch.equal(a, b) for a, b in zip(before, module.parameters()))


@pytest.mark.parametrize(
    ("context_losses", "encoder_losses"),
    [((), ()), (("critic",), ()), ((), ("critic",)), (("actor", "critic"), ("actor",))],
)
def test_loss_routing_decides_what_the_shared_encoder_learns(
    context_losses, encoder_losses, small_spaces, fill
) -> None:
    agent = make_agent(
        "care-toy",
        *small_spaces,
        device="cpu",
        context_losses=context_losses,
        encoder_losses=encoder_losses,
        **SMALL,
    )
    buf = ReplayBuffer(*small_spaces, capacity=400)
    fill(buf, np.random.default_rng(0), 10)
    ctx, exp = params(agent.encoder.context), params(agent.encoder.experts)
    agent.update(buf.sample(np.random.default_rng(1), 8))
    assert changed(ctx, agent.encoder.context) is bool(context_losses)
    assert changed(exp, agent.encoder.experts) is bool(encoder_losses)


@pytest.mark.parametrize(
    ("context_losses", "encoder_losses"),
    [((), ()), (("critic",), ()), ((), ("critic",)), (("actor", "critic"), ("actor",))],
)
def test_a_loss_that_trains_no_part_of_the_encoder_skips_its_gradient(
    context_losses, encoder_losses, small_spaces, fill
) -> None:
    """The update asks for ``d loss / d z`` only for the losses the routing lets train the encoder, and
    learns bit for bit what it learnt when it computed every such gradient and ``route`` dropped it."""
    agents = [
        make_agent(
            "care-toy",
            *small_spaces,
            device="cpu",
            context_losses=context_losses,
            encoder_losses=encoder_losses,
            **SMALL,
        )
        for _ in range(2)
    ]
    agents[1].encoder.trained_by = lambda loss: True  # the former path: every gradient, then dropped
    asked: dict[str, set[bool]] = {"critic": set(), "actor": set()}
    backward = agents[0]._backward

    def recording(name, x, task):
        asked[name].add(x["z"].requires_grad)
        return backward(name, x, task)

    agents[0]._backward = recording
    buf = ReplayBuffer(*small_spaces, capacity=400)
    fill(buf, np.random.default_rng(0), 10)
    for seed in range(3):
        for agent in agents:
            agent.update(buf.sample(np.random.default_rng(seed), 8))
    for loss in asked:
        assert asked[loss] == {loss in context_losses or loss in encoder_losses}, loss
    ours, theirs = agents[0].nets.state_dict(), agents[1].nets.state_dict()
    assert all(torch.equal(w, theirs[name]) for name, w in ours.items())


def test_separate_encoders_for_actor_and_critic(small_spaces, fill) -> None:
    agent = make_agent("care-toy", *small_spaces, device="cpu", share_encoders=False, **SMALL)
    assert agent.actor_encoder is not agent.encoder
    buf = ReplayBuffer(*small_spaces, capacity=400)
    fill(buf, np.random.default_rng(0), 10)
    a, c = params(agent.actor_encoder), params(agent.encoder)
    agent.update(buf.sample(np.random.default_rng(1), 8))
    assert changed(a, agent.actor_encoder) and changed(c, agent.encoder)


@pytest.mark.parametrize("attention", ["dot", "mlp"])
def test_interpretability_readouts(attention, small_spaces, table) -> None:
    agent = make_agent("care-toy", *small_spaces, device="cpu", attention=attention, **SMALL)
    w = agent.encoder.attention_weights(table, states=np.random.default_rng(0).normal(size=(4, 5, 6)))
    assert w.shape == (4, 4)
    np.testing.assert_allclose(w.sum(1), 1.0, rtol=1e-5)
    assert agent.encoder.attention_weights(table).shape == (4, 4)
    z = agent.encoder.context_representations(table)
    assert z.shape == (4, 50) and np.isfinite(z).all()
