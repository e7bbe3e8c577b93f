"""Network building blocks. Ensembles (twin critics, the k CARE encoders) are one batched matmul per
layer (``torch.baddbmm`` over a leading member axis), never a Python loop over members; the one loop is
in the backward of :func:`min_over_members`, where each member takes a product on its own rows."""

from __future__ import annotations

import math

import torch
from torch import nn

from agents.common.device import cpu_features


def init_weights(module: nn.Module, scheme: str, generator: torch.Generator | None = None) -> None:
    """Initialise every ``nn.Linear`` and :class:`EnsembleLinear` inside ``module`` with ``scheme``
    weights and zero biases, and every ``nn.Embedding`` with standard-normal rows (PyTorch's own
    default), all drawn from ``generator`` so that nothing depends on torch's global random state.

    ``scheme``: ``"orthogonal"`` (bcmdp's default; the CARE paper does not name one) or
    ``"xavier_uniform"`` (the authors' released code). Each member of an ensemble is initialised as the
    ``nn.Linear`` it stands for (on its ``(out, in)`` view)."""
    fill = {"orthogonal": nn.init.orthogonal_, "xavier_uniform": nn.init.xavier_uniform_}[scheme]
    for m in module.modules():
        if isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, generator=generator)
        elif isinstance(m, nn.Linear):
            fill(m.weight, generator=generator)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, EnsembleLinear):
            with torch.no_grad():
                for w in m.weight:  # init only; the forward pass has no loop
                    fill(w.T, generator=generator)
                m.bias.zero_()


class EnsembleLinear(nn.Module):
    """``n`` independent linear layers applied in one ``baddbmm``.

    Weight ``(n, in, out)``, bias ``(n, 1, out)``. Input ``(n, B, in)`` (one batch per member) or
    ``(B, in)`` (the same batch for every member, broadcast without a copy); output ``(n, B, out)``,
    contiguous (so the next layer's ``baddbmm`` reads it as is).
    """

    def __init__(self, n: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.n, self.in_features, self.out_features = n, in_features, out_features
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(n, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.zeros(n, 1, out_features))

    def forward(self, x: torch.Tensor | tuple[torch.Tensor, ...]) -> torch.Tensor:
        if isinstance(x, tuple):
            return self._on_parts(x)
        if self.out_features == 1 and _row_sum_beats_gemv(x):
            # a single output (a Q value) as a product and a row sum
            return (x * self.weight.transpose(1, 2)).sum(-1, keepdim=True) + self.bias
        if x.dim() == 2:
            # one shared batch: a stride-0 member axis, so neither the input nor the output is copied
            # (a single (B, in) x (in, n * out) GEMM would need its output transposed to (n, B, out))
            x = x.expand(self.n, *x.shape)
        return torch.baddbmm(self.bias, x, self.weight)

    def _on_parts(self, parts: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """The layer on the concatenation of ``parts`` along the feature axis. When most input columns
        need no gradient but some do (the actor's loss reads the critics with ``z`` fixed and the action
        free), each part meets its own rows of the weight, so that the backward computes the input
        gradient of the parts that need one only."""
        frozen = sum(p.shape[-1] for p in parts if not needs_grad(p))
        if self.out_features == 1 or frozen == self.in_features or 2 * frozen < self.in_features:
            return self(torch.cat(parts, dim=-1))
        y, start = self.bias, 0
        for part in parts:
            w = self.weight[:, start : start + part.shape[-1]]
            start += part.shape[-1]
            y = torch.baddbmm(y, part.expand(self.n, *part.shape) if part.dim() == 2 else part, w)
        return y

    def extra_repr(self) -> str:
        return f"n={self.n}, in_features={self.in_features}, out_features={self.out_features}"


def needs_grad(t: torch.Tensor) -> bool:
    """``t.requires_grad``, also inside ``torch.func.vmap`` (where a batched tensor reports False): seeds
    trained as one batch (:mod:`agents.batched`) take the same code path as a seed trained alone."""
    while torch._C._functorch.is_batchedtensor(t):
        t = torch._C._functorch.get_unwrapped(t)
    return t.requires_grad


_avx512: bool | None = None


def _row_sum_beats_gemv(x: torch.Tensor) -> bool:
    """Whether a one-output layer on ``x`` is faster as a product and a row sum than as a one-column
    GEMM. Decided by the CPU's kind, never by timing, so that a seed gives the same numbers on every run
    of one machine. Measured fwd + bwd of ``(2, 1280, 400) -> (2, 1280, 1)``, one thread: on an AVX2
    AMD EPYC (no AVX-512) the GEMM ran at about 1 % of the matmul rate, 3x slower than the row sum; on
    an AVX-512 + AMX Xeon the GEMM took 0.98 ms against the row sum's 1.89 ms in fp32, and 0.87 ms against
    2.80 ms under bf16 autocast (where the product would also mix bf16 activations with fp32 weights)."""
    global _avx512
    if x.device.type != "cpu" or x.dtype != torch.float32:
        return False
    if _avx512 is None:
        _avx512 = "avx512f" in cpu_features()[1]
    return not _avx512


class EnsembleMLP(nn.Module):
    """``n`` MLPs of identical shape evaluated together: ``in -> hidden x layers -> out``, ReLU between
    layers, none after the last. ``layers`` counts the hidden layers (0 means a single linear map).
    The ReLUs work in place on the layer outputs (no extra activation buffer; autograd keeps the ReLU's
    output, which is all its backward and the next layer's need)."""

    def __init__(self, n: int, in_features: int, hidden: int, out_features: int, layers: int) -> None:
        super().__init__()
        dims = [in_features] + [hidden] * layers + [out_features]
        self.layers = nn.ModuleList(EnsembleLinear(n, a, b) for a, b in zip(dims[:-1], dims[1:]))

    def forward(
        self, x: torch.Tensor | tuple[torch.Tensor, ...], hidden: list[torch.Tensor] | None = None
    ) -> torch.Tensor:
        """``x``: ``(B, in)``, ``(n, B, in)``, or a tuple of such tensors whose features concatenate to
        ``in`` (see :meth:`EnsembleLinear._on_parts`). ``hidden``, if given, receives each hidden
        layer's output after its ReLU, ``(n, B, hidden)``."""
        for i, layer in enumerate(self.layers):
            if i:
                x = torch.relu_(x)
                if hidden is not None:
                    hidden.append(x)
            x = layer(x)
        return x


def select_head(out: torch.Tensor, task_id: torch.Tensor | None, n_heads: int) -> torch.Tensor:
    """``(..., B, n_heads * F) -> (..., B, F)``: each sample's block of the output layer, the one of its
    task (``n_heads == 1``: the output itself, ``task_id`` unread)."""
    if n_heads == 1:
        return out
    out = out.unflatten(-1, (n_heads, -1))
    index = task_id.view(*([1] * (out.dim() - 3)), -1, 1, 1).expand(*out.shape[:-2], 1, out.shape[-1])
    return out.gather(-2, index).squeeze(-2)


def min_over_members(
    net: EnsembleMLP, parts: tuple[torch.Tensor, ...], task_id: torch.Tensor | None = None, n_heads: int = 1
) -> torch.Tensor:
    """``min_m select_head(net(parts), task_id, n_heads)[m, b]`` for a net of one output per head,
    ``(B,)`` in float32, with a backward that runs each row through its minimising member only.

    The gradient of a minimum flows to one member per row (as ``tensor.min(dim=0)``'s does), so
    autograd's backward through the whole ensemble spends half of its input-gradient FLOPs on exact
    zeros for twin critics; this one partitions the rows by member instead. The gradient reaches the
    ``parts`` only (2-D, shared by every member): the net's parameters must not require grad (the actor's
    loss reads frozen critics). The forward is the ensemble's own, so values (and ties) equal
    ``net(parts)...min(dim=0)``'s. The partition's sizes are read on the host, a device sync on a GPU:
    for CPU updates."""
    if any(p.requires_grad for p in net.parameters()):
        raise ValueError("min_over_members: the ensemble's parameters must not require grad (freeze them)")
    if any(p.dim() != 2 for p in parts):
        raise ValueError(f"min_over_members: parts must be (B, F), got {[tuple(p.shape) for p in parts]}")
    return _MinOverMembers.apply(net, task_id, n_heads, *parts)


class _MinOverMembers(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx, net: EnsembleMLP, task_id: torch.Tensor | None, n_heads: int, *parts: torch.Tensor
    ) -> torch.Tensor:
        hidden: list[torch.Tensor] = []
        out = net(parts, hidden)  # the ensemble's own forward; grad mode is off in here
        values, member = select_head(out, task_id, n_heads).squeeze(-1).float().min(dim=0)
        ctx.net, ctx.dtype, ctx.multi_head = net, out.dtype, n_heads > 1
        ctx.widths, ctx.dtypes = [p.shape[-1] for p in parts], [p.dtype for p in parts]
        ctx.save_for_backward(member, task_id, *hidden)
        return values

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        member, task_id, *hidden = ctx.saved_tensors
        layers, dtype = ctx.net.layers, ctx.dtype
        needs = ctx.needs_input_grad[3:]
        grads = [
            torch.empty(len(member), w, dtype=d, device=grad.device) if need else None
            for w, d, need in zip(ctx.widths, ctx.dtypes, needs)
        ]
        order = torch.argsort(member, stable=True)
        start = 0
        # a loop over the members (two critics): each takes a GEMM on its own rows
        for m, count in enumerate(torch.bincount(member, minlength=layers[0].n).tolist()):
            rows, start = order[start : start + count], start + count
            if not count:
                continue
            g = torch.zeros(count, layers[-1].out_features, dtype=dtype, device=grad.device)
            heads = task_id[rows] if ctx.multi_head else 0
            g[torch.arange(count, device=grad.device), heads] = grad[rows].to(dtype)
            for i in range(len(layers) - 1, -1, -1):  # the input gradient of layer i
                w = layers[i].weight[m].to(dtype)
                if i:  # through the ReLU: autograd's own kernel for it (a masked fill is 20x slower here)
                    g = torch.ops.aten.threshold_backward(g @ w.T, hidden[i - 1][m, rows], 0.0)
                    continue
                first = 0
                for k, width in enumerate(ctx.widths):
                    if grads[k] is not None:
                        grads[k][rows] = (g @ w[first : first + width].T).to(grads[k].dtype)
                    first += width
        return None, None, None, *grads


def mlp(in_features: int, hidden: int, out_features: int, layers: int) -> nn.Sequential:
    """A plain MLP ``in -> hidden x layers -> out`` with ReLU between layers (``layers`` hidden layers), in
    place on each layer's output (as in :class:`EnsembleMLP`)."""
    dims = [in_features] + [hidden] * layers + [out_features]
    mods: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        if i:
            mods.append(nn.ReLU(inplace=True))
        mods.append(nn.Linear(a, b))
    return nn.Sequential(*mods)
