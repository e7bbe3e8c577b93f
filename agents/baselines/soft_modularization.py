"""Soft Modularization (Yang, Xu, Wu & Wang, "Multi-Task Reinforcement Learning with Soft
Modularization", NeurIPS 2020, section 4): the actor and each critic are a *base network* of ``L`` layers
of ``m`` modules and a *routing network* that, from the state embedding and the task embedding, outputs
soft weights connecting the modules of consecutive layers, so each task routes the shared modules its
own way.

Per network, with ``x`` its input (the state for the actor, state :: action for a critic):

```
f(x)   = Linear(x)                                    state embedding (width D = hidden_dim), ReLU
e      = Linear_r(x) * h(task)                        routing input; h: two-layer MLP of the one-hot id
p^1    = W_d^1 ReLU(e)                                logits of the first connection (m x m)
p^l+1  = W_d^l+1 ReLU(W_u^l softmax(p^l) * e)         eq. 5 of the paper
w^l    = softmax over i of p^l[j, i]                  weight of module i (layer l) into module j (l + 1)
g^1_i  = M^1_i(ReLU(f(x)))                            the first layer's modules all read f(x)
g^l+1_j = M^l+1_j(ReLU(sum_i w^l[j, i] g^l_i))        base network
out    = head(ReLU(mean_i g^L_i))                     the last layer's modules averaged (released code)
```

CARE paper rows ("Soft Modularization"): MT10 0.73 +- 0.043 (2M steps, table 1), 0.33 +- 0.036 (100K,
table 2), 0.64 +- 0.052 (500K, table 12); MT50 0.50 +- 0.035 (2M, table 3), 0.20 +- 0.023 (100K,
table 4), 0.47 +- 0.012 (500K, table 13); MT10 held out 0.10 +- 0.089 (table 7). Hyperparameters:
appendix table "Soft Modularization": the task encoder a two-layer feedforward network with hidden and
output size 50, the routing network 4 layers of 4 modules, a temperature per task. Where the paper is
silent: each module is ``hidden_dim`` (400) wide as in the authors' released code
(facebookresearch/mtrl, ``SoftModularizedMLP``), and its last layer's modules are averaged as there;
the routing recursion follows Yang et al. (fed the previous layer's normalised weights). The task
reaches the networks only through the routing (the base network reads the state), so a held-out task
has nothing to generalise from.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from agents.common.nets import EnsembleLinear, mlp
from agents.common.spaces import ObsSpec
from agents.sac.config import SACConfig
from agents.sac.networks import StateTaskInput, bound_log_std
from agents.sac.parts import Method, Parts


@dataclass(frozen=True)
class SoftModConfig(SACConfig):
    """Soft Modularization on multi-task SAC (CARE paper, appendix table "Soft Modularization")."""

    name: str = "soft-mod"
    task_input: str = "none"
    """The task reaches the networks through the routing network only."""
    module_layers: int = 4
    """Layers L of the base network (paper: "routing network size: 4 layers")."""
    modules_per_layer: int = 4
    """Modules m per layer (paper: "4 modules per layer")."""
    module_dim: int | None = None
    """Width d of each module; None: ``hidden_dim`` (the released code's module width)."""
    task_encoder_hidden: int = 50
    """Hidden units of the two-layer task encoder h (paper: 50)."""
    task_encoder_dim: int = 50
    """Output size of the task encoder, and of the routing input e (paper: 50)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.module_layers < 2 or self.modules_per_layer < 1:
            raise ValueError("soft-mod needs module_layers >= 2 and modules_per_layer >= 1")
        if self.task_input != "none" or self.multi_head:
            raise ValueError(
                "soft-mod reads the task through its routing only: task_input='none', multi_head=False"
            )


class SoftModularNet(nn.Module):
    """One soft-modular network ``(x, task) -> (B, out_dim)`` (the module docstring has the equations)."""

    def __init__(self, in_dim: int, out_dim: int, n_tasks: int, cfg: SoftModConfig) -> None:
        super().__init__()
        m, d = cfg.modules_per_layer, cfg.module_dim or cfg.hidden_dim
        self.m, self.n_tasks = m, n_tasks
        self.embed = nn.Linear(in_dim, cfg.hidden_dim)
        self.route_embed = nn.Linear(in_dim, cfg.task_encoder_dim)
        self.task_encoder = mlp(n_tasks, cfg.task_encoder_hidden, cfg.task_encoder_dim, 1)
        self.w_d = nn.ModuleList(nn.Linear(cfg.task_encoder_dim, m * m) for _ in range(cfg.module_layers - 1))
        self.w_u = nn.ModuleList(nn.Linear(m * m, cfg.task_encoder_dim) for _ in range(cfg.module_layers - 2))
        dims = [cfg.hidden_dim] + [d] * cfg.module_layers
        self.layers = nn.ModuleList(EnsembleLinear(m, a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.head = nn.Linear(d, out_dim)

    def routing(self, x: torch.Tensor, task: torch.Tensor) -> list[torch.Tensor]:
        """The ``L - 1`` connection weights, each ``(B, m, m)``: ``[b, j, i]`` is the weight of module
        ``i`` of a layer into module ``j`` of the next; every row sums to 1 over ``i``."""
        one_hot = nn.functional.one_hot(task, self.n_tasks).to(x.dtype)
        e = self.route_embed(x) * self.task_encoder(one_hot)
        weights = [self._normalise(self.w_d[0](torch.relu(e)))]
        for w_d, w_u in zip(self.w_d[1:], self.w_u):
            weights.append(self._normalise(w_d(torch.relu(w_u(weights[-1].flatten(1).to(e.dtype)) * e))))
        return weights

    def _normalise(self, logits: torch.Tensor) -> torch.Tensor:
        return torch.softmax(logits.float().view(-1, self.m, self.m), dim=-1)

    def forward(self, x: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        weights = self.routing(x, task)
        g = self.layers[0](torch.relu(self.embed(x)))  # (m, B, d)
        for w, layer in zip(weights, self.layers[1:]):
            # u_j = sum_i w[:, j, i] g_i as an element-wise product and sum (m is small)
            u = (w.permute(1, 2, 0).unsqueeze(-1).to(g.dtype) * g.unsqueeze(0)).sum(1)
            g = layer(torch.relu(u))
        return self.head(torch.relu(g.mean(0)))


class SoftModActor(nn.Module):
    """The tanh-Gaussian actor as a soft-modular network."""

    def __init__(self, in_dim: int, spec: ObsSpec, cfg: SoftModConfig) -> None:
        super().__init__()
        self.net = SoftModularNet(in_dim, 2 * spec.action_dim, spec.n_tasks, cfg)
        self.cfg = cfg

    def forward(self, z: torch.Tensor, task_id: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.net(z, task_id).float().chunk(2, dim=-1)
        return mean, bound_log_std(log_std, self.cfg)


class SoftModTwinCritic(nn.Module):
    """Twin Q functions, each a soft-modular network of state :: action: ``-> (2, B)``."""

    def __init__(self, in_dim: int, spec: ObsSpec, cfg: SoftModConfig, n_critics: int = 2) -> None:
        super().__init__()
        self.q = nn.ModuleList(
            SoftModularNet(in_dim + spec.action_dim, 1, spec.n_tasks, cfg) for _ in range(n_critics)
        )

    def forward(self, z: torch.Tensor, action: torch.Tensor, task_id: torch.Tensor) -> torch.Tensor:
        x = torch.cat([z, action.to(z.dtype)], dim=-1)
        return torch.stack([q(x, task_id).squeeze(-1) for q in self.q]).float()


def build(spec: ObsSpec, cfg: SoftModConfig) -> Parts:
    encoder = StateTaskInput(spec, one_hot=False)
    return Parts(
        encoder=encoder,
        actor=SoftModActor(encoder.out_dim, spec, cfg),
        critic=SoftModTwinCritic(encoder.out_dim, spec, cfg),
    )


METHOD = Method(
    name="soft-mod",
    config=SoftModConfig,
    build=build,
    summary="Soft Modularization (Yang et al. 2020): modules routed per task by a routing network",
)
