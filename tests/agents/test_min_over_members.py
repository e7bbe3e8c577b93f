"""The actor's loss reads the twin critics' minimum with a backward that runs each sample through its
minimising critic only (agents.common.nets.min_over_members): the same values as the ensemble's own
forward, the same input gradients as autograd's backward through both critics, the agent's choice of
path, and an update that learns the same with it as without it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents import make_agent
from agents.common import ReplayBuffer
from agents.common.nets import EnsembleMLP, init_weights, min_over_members, select_head

from .conftest import TASKS, assert_same_metrics, assert_same_weights

SMALL = {"hidden_dim": 32, "hidden_layers": 2, "batch_per_task": 8}


def frozen_ensemble(in_features: int, hidden: int, out: int, layers: int, seed: int = 0) -> EnsembleMLP:
    net = EnsembleMLP(2, in_features, hidden, out, layers)
    init_weights(net, "orthogonal", generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():  # non-zero biases, so that the ReLUs' masks differ between the members
        for layer in net.layers:
            layer.bias.normal_(0.0, 0.3, generator=torch.Generator().manual_seed(seed + 1))
    return net.requires_grad_(False)


def both_paths(net, z, action, task_id=None, n_heads=1, autocast=False):
    """(values, action gradient) of the row-partitioned path and of autograd's through both members, for
    the loss ``sum_b w_b min_m Q_m[b]`` with uneven weights ``w``."""
    weights = torch.linspace(-1.0, 2.0, len(z))
    results = []
    for fast in (True, False):
        a = action.clone().requires_grad_()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            parts = (z.to(torch.bfloat16) if autocast else z, a)
            if fast:
                q = min_over_members(net, parts, task_id, n_heads)
            else:
                out = select_head(net(parts), task_id, n_heads)
                q = out.squeeze(-1).float().min(dim=0).values
        (q * weights).sum().backward()
        results.append((q.detach(), a.grad))
    return results


@pytest.mark.parametrize("heads", [1, 5])
@pytest.mark.parametrize("layers", [0, 1, 3])
def test_values_equal_the_ensembles_and_gradients_autograds_through_both_members(heads, layers):
    g = torch.Generator().manual_seed(7)
    rows, width, act = 300, 40, 4
    net = frozen_ensemble(width + act, 64, heads, layers)
    z, action = torch.randn(rows, width, generator=g), torch.rand(rows, act, generator=g) * 2 - 1
    task_id = torch.randint(0, heads, (rows,), generator=g)
    (q_fast, g_fast), (q_ref, g_ref) = both_paths(net, z, action, task_id, heads)
    assert torch.equal(q_fast, q_ref)  # the forward is the ensemble's own
    torch.testing.assert_close(g_fast, g_ref, rtol=1e-5, atol=1e-6)
    assert g_ref.abs().sum() > 0


def test_both_members_are_the_minimum_of_some_rows_and_each_row_gets_its_own_members_gradient():
    """The gradient of each row comes from its minimising member: checked against each member alone."""
    g = torch.Generator().manual_seed(3)
    net = frozen_ensemble(12, 32, 1, 2, seed=5)
    z, action = torch.randn(200, 8, generator=g), torch.randn(200, 4, generator=g)
    q = net((z, action))[..., 0]
    member = q.min(dim=0).indices
    assert 0 < int(member.sum()) < len(member)  # both critics are the minimum somewhere
    a = action.clone().requires_grad_()
    min_over_members(net, (z, a)).sum().backward()
    for m in (0, 1):
        b = action.clone().requires_grad_()
        net((z, b))[m, :, 0].sum().backward()
        rows = member == m
        torch.testing.assert_close(a.grad[rows], b.grad[rows], rtol=1e-5, atol=1e-6)


def test_ties_send_the_gradient_to_the_first_member_as_autograd_does():
    net = frozen_ensemble(10, 16, 1, 2)
    with torch.no_grad():
        for layer in net.layers:  # member 1 a copy of member 0: every row a tie
            layer.weight[1] = layer.weight[0]
            layer.bias[1] = layer.bias[0]
    g = torch.Generator().manual_seed(0)
    z, action = torch.randn(50, 6, generator=g), torch.randn(50, 4, generator=g)
    (q_fast, g_fast), (q_ref, g_ref) = both_paths(net, z, action)
    assert torch.equal(q_fast, q_ref)
    torch.testing.assert_close(g_fast, g_ref, rtol=1e-5, atol=1e-6)


def test_bf16_autocast_gives_autograds_gradient_in_the_inputs_dtype():
    g = torch.Generator().manual_seed(1)
    net = frozen_ensemble(24, 64, 1, 2)
    z, action = torch.randn(128, 20, generator=g), torch.rand(128, 4, generator=g)
    (q_fast, g_fast), (q_ref, g_ref) = both_paths(net, z, action, autocast=True)
    assert torch.equal(q_fast, q_ref)
    assert g_fast.dtype == action.dtype == torch.float32
    torch.testing.assert_close(g_fast, g_ref, rtol=2e-2, atol=1e-3)  # bf16 products, the same ones


def test_trainable_parameters_or_batched_parts_are_refused():
    net = EnsembleMLP(2, 6, 8, 1, 1)
    with pytest.raises(ValueError, match="must not require grad"):
        min_over_members(net, (torch.zeros(3, 2), torch.zeros(3, 4)))
    net.requires_grad_(False)
    with pytest.raises(ValueError, match=r"parts must be \(B, F\)"):
        min_over_members(net, (torch.zeros(2, 3, 6),))


def test_the_agent_takes_the_row_partitioned_path_on_the_cpu_in_eager_mode_only(small_spaces):
    assert make_agent("sac-toy", *small_spaces, device="cpu", **SMALL).argmin_backward
    assert make_agent("care-toy", *small_spaces, device="cpu", **SMALL).argmin_backward
    # PCGrad differentiates the loss under torch.func.vmap; a compiled update traces it
    assert not make_agent("pcgrad-toy", *small_spaces, device="cpu", **SMALL).argmin_backward
    compiled = make_agent("sac-toy", *small_spaces, device="cpu", compile_mode="default", **SMALL)
    assert not compiled.argmin_backward


@pytest.mark.parametrize("preset", ["sac-toy", "care-toy", "mh-sac-toy", "care-mh-toy", "sac-te-toy"])
def test_an_update_learns_the_same_with_the_row_partitioned_backward(preset, small_spaces, fill):
    """Two agents from one seed on the same batches, one as the code runs, the other with the critics'
    minimum read by autograd: the same losses and, after the updates, the same weights to a small
    fraction of one Adam step."""
    agents = [make_agent(preset, *small_spaces, device="cpu", seed=4, **SMALL) for _ in range(2)]
    agents[1].argmin_backward = False
    assert agents[0].argmin_backward
    buf = ReplayBuffer(*small_spaces, capacity=400)
    fill(buf, np.random.default_rng(0), 12)
    for seed in range(3):
        batch = buf.sample(np.random.default_rng(seed), 8, True)
        m_fast, m_ref = (a.update(batch) for a in agents)
        assert "actor_loss" in m_fast
        assert_same_metrics(m_fast, m_ref)
    assert_same_weights(*agents)
    assert len(batch.task_id) == TASKS * 8
