"""The batched building blocks: an ensemble layer is its members' linear maps (values and gradients, for
a shared and a per-member batch, one output or many), in-place ReLUs leave their inputs alone, and the
layers work under ``torch.func`` transforms (which per-task gradient rules use)."""

from __future__ import annotations

import pytest
import torch

from agents.common import EnsembleLinear, EnsembleMLP, mlp, nets


def _members(ens: EnsembleMLP, x: torch.Tensor) -> torch.Tensor:
    """The ensemble's output computed member by member with plain matmuls (the definition)."""
    out = []
    for j in range(ens.layers[0].n):
        h = x if x.dim() == 2 else x[j]
        for i, layer in enumerate(ens.layers):
            if i:
                h = torch.relu(h)
            h = h @ layer.weight[j] + layer.bias[j]
        out.append(h)
    return torch.stack(out)


@pytest.mark.parametrize("out_features", [1, 3])
@pytest.mark.parametrize("shared", [True, False])
def test_ensemble_mlp_is_its_members_values_and_gradients(shared: bool, out_features: int) -> None:
    g = torch.Generator().manual_seed(0)
    ens = EnsembleMLP(3, 5, 16, out_features, layers=2).double()  # float64: compare the maths only
    for p in ens.parameters():
        with torch.no_grad():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype))
    x = torch.randn((7, 5) if shared else (3, 7, 5), generator=g, dtype=torch.float64, requires_grad=True)
    y = ens(x)
    assert y.shape == (3, 7, out_features) and y.is_contiguous()
    grads = torch.autograd.grad(y.square().sum(), [x, *ens.parameters()])

    x_ref = x.detach().clone().requires_grad_()
    y_ref = _members(ens, x_ref)
    ref = torch.autograd.grad(y_ref.square().sum(), [x_ref, *ens.parameters()])
    torch.testing.assert_close(y, y_ref)
    for a, b in zip(grads, ref):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("grad", [(False, True), (True, False), (True, True), (False, False)])
def test_an_ensemble_on_feature_parts_is_the_ensemble_on_their_concatenation(grad) -> None:
    """A tuple input ``(z, action)`` is ``cat([z, action])`` in values and in every gradient, whichever
    parts need one (the actor's loss: only the action does, and only its input gradient is computed)."""
    g = torch.Generator().manual_seed(1)
    ens = EnsembleMLP(2, 9, 16, 1, layers=2).double()
    for p in ens.parameters():
        with torch.no_grad():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype))
    z0, a0 = (torch.randn(7, d, generator=g, dtype=torch.float64) for d in (6, 3))
    z, a = z0.clone().requires_grad_(grad[0]), a0.clone().requires_grad_(grad[1])
    zc, ac = z0.clone().requires_grad_(grad[0]), a0.clone().requires_grad_(grad[1])
    y, y_cat = ens((z, a)), ens(torch.cat([zc, ac], dim=-1))
    torch.testing.assert_close(y, y_cat)
    inputs = [t for t in (z, a) if t.requires_grad]
    inputs_cat = [t for t in (zc, ac) if t.requires_grad]
    params = list(ens.parameters())
    for a_, b_ in zip(
        torch.autograd.grad(y.square().sum(), inputs + params),
        torch.autograd.grad(y_cat.square().sum(), inputs_cat + params),
    ):
        torch.testing.assert_close(a_, b_)


@pytest.mark.parametrize("avx512", [False, True])
def test_a_one_output_layer_is_a_row_sum_without_avx512_and_a_gemm_with_it(monkeypatch, avx512) -> None:
    """The two forms of a Q layer (chosen by the CPU's kind) give the members' values and gradients."""
    monkeypatch.setattr(nets, "_avx512", avx512)
    torch.manual_seed(0)
    layer = EnsembleLinear(2, 8, 1)
    x = torch.randn(2, 5, 8, requires_grad=True)
    y = layer(x)
    assert ("Baddbmm" in y.grad_fn.name()) is avx512
    expected = torch.stack([x[j] @ layer.weight[j] + layer.bias[j] for j in range(2)])
    torch.testing.assert_close(y, expected)
    (g_x,) = torch.autograd.grad((y * torch.arange(10.0).view(2, 5, 1)).sum(), x)
    (e_x,) = torch.autograd.grad((expected * torch.arange(10.0).view(2, 5, 1)).sum(), x)
    torch.testing.assert_close(g_x, e_x)


def test_in_place_relus_leave_the_input_and_saved_tensors_intact() -> None:
    net = mlp(4, 8, 2, layers=2)
    x = torch.randn(5, 4) - 1.0  # many negative entries: an in-place ReLU on x would change it
    before = x.clone()
    x.requires_grad_()
    y = net(x)
    y.sum().backward()
    torch.testing.assert_close(x.detach(), before, rtol=0, atol=0)
    ref = torch.nn.Sequential(*(torch.nn.ReLU() if isinstance(m, torch.nn.ReLU) else m for m in net))
    x2 = before.clone().requires_grad_()
    ref(x2).sum().backward()
    torch.testing.assert_close(x.grad, x2.grad)


def test_ensemble_layers_work_under_vmap_and_grad() -> None:
    """Per-group gradients with ``torch.func`` (as a per-task gradient rule computes them) equal the
    gradients of each group's loss taken one at a time."""
    torch.manual_seed(0)
    ens = EnsembleMLP(2, 5, 8, 1, layers=2)
    params = dict(ens.named_parameters())
    xs = torch.randn(3, 4, 5)  # 3 groups of 4 samples

    def loss(p, x):
        return torch.func.functional_call(ens, p, (x,)).square().mean()

    per_group = torch.func.vmap(torch.func.grad(loss), in_dims=(None, 0))(params, xs)
    for i in range(3):
        one = torch.func.grad(loss)(params, xs[i])
        for k in params:
            torch.testing.assert_close(per_group[k][i], one[k])

    def action_loss(a, z):  # the actor's loss through frozen critics: z fixed, the action free
        return torch.func.functional_call(ens, params, ((z, a),)).square().mean()

    zs, acts = xs[..., :4], xs[..., 4:]
    per_group = torch.func.vmap(torch.func.grad(action_loss))(acts, zs)
    for i in range(3):
        torch.testing.assert_close(per_group[i], torch.func.grad(action_loss)(acts[i], zs[i]))


def test_ensemble_linear_refuses_nothing_it_documents() -> None:
    layer = EnsembleLinear(2, 3, 4)
    assert layer(torch.zeros(6, 3)).shape == (2, 6, 4)
    assert layer(torch.zeros(2, 6, 3)).shape == (2, 6, 4)
    assert "n=2, in_features=3, out_features=4" in repr(layer)
