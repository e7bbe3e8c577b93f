"""K seeds of one method as one batched agent: every network, target, temperature and Adam state of the
K :class:`~agents.sac.agent.SACAgent` objects is a slice of one tensor with a leading seed axis, and one
update runs every seed's SAC step with one forward and one backward per loss
(``torch.func.vmap`` of ``torch.func.functional_call`` over the stacked parameters).

Each seed's agent stays a complete :class:`SACAgent` whose parameters, targets, temperatures and Adam
moments are views of its row of the stacked tensors: it acts, evaluates and checkpoints exactly as an
agent trained alone, and a checkpoint written from it is a one-seed checkpoint. The batched update is
the per-seed update of :meth:`SACAgent.update` with the seed axis in front:

- each seed draws its policy noise from its own generator, in the same order as alone;
- each seed's gradient is the gradient of its own objective (the method's gradient rule applied to its
  own per-sample losses, :meth:`~agents.sac.parts.GradientRule.objective`); the seeds' objectives are
  summed, and the gradient of a sum with respect to disjoint parameters is each term's own;
- Adam is element-wise, so one fused Adam call is each seed's own Adam step, and one foreach call each
  seed's Polyak step of the targets.

On the CPU every product, Adam and Polyak step runs on each seed's own tensors (see the kernels below),
so that a seed's numbers are those of its run alone to the last bit nearly always; on a GPU they run
once over the stacked tensors (docs/agents.md, "Seeds as one batch").

A gradient rule that is not the gradient of one objective but a weighted sum of per-task gradients
(PCGrad's projection, :meth:`~agents.sac.parts.GradientRule.task_weights`) nests its task axis inside
the seed axis: every seed's per-task gradients in one ``vmap`` over seeds of the rule's ``vmap`` over
tasks, each seed's weights from its own Gram matrix and random order. On the CPU such a method's seeds
take their own updates in turn instead, on their views of the stacked tensors (a CPU gains nothing from
batching). ``compile_mode``, and a rule that is neither, are refused with a message
(:class:`SeedBatchError`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from agents.common.buffer import Batch
from agents.sac.agent import SACAgent, finish_update
from agents.sac.config import SACConfig
from agents.sac.losses import soft_q_target, squashed_gaussian, temperature_loss
from agents.sac.parts import LOSSES, GradientRule, accumulate_grad, task_gradients, task_groups

Params = dict[str, torch.Tensor]

CONTEXT_KEYS = ("task_id", "embedding", "embedding_table")
"""Observation keys that every seed's batch holds alike when the seeds share a batch layout (the same
tasks in the same order): passed once to the vmapped networks instead of once per seed."""


# -- kernels that round as each seed's own call ------------------------------------------------------
# Inside the vmapped networks, the products run through these ops. On the CPU their vmap rules run each
# seed's own product (the kernel and reduction order its run alone uses: a batched product of the seeds
# runs on another kernel, and vmap's own rule for baddbmm adds the bias after a bmm, which rounds
# differently from the fused product); autograd records each call as any product, so the backward
# rounds as the seed's own too. Elsewhere (CUDA, where a batched product is what makes the seeds cheap)
# baddbmm runs once over seeds x members and the others take vmap's own batched rules.
ALIGNMENT = 64
"""Bytes to which torch's CPU allocator aligns a new tensor."""


@torch.library.custom_op("bcmdp::seeds_baddbmm", mutates_args=())
def _seeds_baddbmm(bias: torch.Tensor, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    return torch.baddbmm(bias, x, weight)


@torch.library.custom_op("bcmdp::seeds_linear", mutates_args=())
def _seeds_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    return torch.nn.functional.linear(x, weight, bias)


@torch.library.custom_op("bcmdp::seeds_matmul", mutates_args=())
def _seeds_matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.matmul(a, b)


def _each_seed(info: Any, in_dims: Sequence[int | None], fn: Callable[..., torch.Tensor], *args: Any):  # type: ignore[no-untyped-def]
    """``fn`` on each seed's slice of ``args`` (``None`` and unbatched arguments shared), stacked."""

    def take(t: Any, d: int | None, k: int) -> Any:
        if d is None:
            return t
        # a seed's slice laid out as its tensor alone: CPU matmul kernels round by the operands' strides
        # and memory alignment. With the seed axis first, the slice has the strides of the seed's own
        # tensor (a view of a parameter stays that view) and only its offset may break the alignment
        # of a new tensor; with the seed axis elsewhere (an op on an unbatched input put it there), the
        # seed's own tensor is the op's fresh, contiguous output.
        if d != 0:
            return t.select(d, k).contiguous()
        t = t.select(0, k)
        return t.clone() if t.is_contiguous() and t.data_ptr() % ALIGNMENT else t

    out = [fn(*(take(t, d, k) for t, d in zip(args, in_dims))) for k in range(info.batch_size)]
    return torch.stack(out), 0


@torch.library.register_vmap("bcmdp::seeds_baddbmm")
def _seeds_baddbmm_vmap(info: Any, in_dims: Sequence[int | None], bias, x, weight):  # type: ignore[no-untyped-def]
    return _each_seed(info, in_dims, torch.baddbmm, bias, x, weight)


@torch.library.custom_op("bcmdp::stacked_baddbmm", mutates_args=())
def _stacked_baddbmm(bias: torch.Tensor, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    return torch.baddbmm(bias, x, weight)


@torch.library.register_vmap("bcmdp::stacked_baddbmm")
def _stacked_baddbmm_vmap(info: Any, in_dims: Sequence[int | None], bias, x, weight):  # type: ignore[no-untyped-def]
    """One fused baddbmm over seeds x members (vmap's own rule would add the bias after a bmm)."""
    k = info.batch_size
    a, b, c = (
        t.movedim(d, 0) if d is not None else t.expand(k, *t.shape)
        for t, d in zip((bias, x, weight), in_dims)
    )
    n = c.shape[1]
    flat = [t.reshape(k * n, *t.shape[2:]) for t in (a.expand(k, n, *a.shape[2:]), b, c)]
    out = torch.baddbmm(*flat)
    return out.view(k, n, *out.shape[1:]), 0


@torch.library.register_vmap("bcmdp::seeds_linear")
def _seeds_linear_vmap(info: Any, in_dims: Sequence[int | None], x, weight, bias):  # type: ignore[no-untyped-def]
    return _each_seed(info, in_dims, torch.nn.functional.linear, x, weight, bias)


@torch.library.register_vmap("bcmdp::seeds_matmul")
def _seeds_matmul_vmap(info: Any, in_dims: Sequence[int | None], a, b):  # type: ignore[no-untyped-def]
    return _each_seed(info, in_dims, torch.matmul, a, b)


class _SeedKernels(torch.overrides.TorchFunctionMode):
    """Routes the vmapped networks' products through the ops above: ``baddbmm`` through each seed's own
    (``each_seed``, the CPU's default) or one stacked product, ``linear`` and ``matmul`` through each
    seed's own with ``each_seed`` (else vmap's batched rules)."""

    def __init__(self, each_seed: bool) -> None:
        super().__init__()
        self.each_seed = each_seed

    def __torch_function__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
        kwargs = kwargs or {}
        batched = any(isinstance(t, torch.Tensor) and torch._C._functorch.is_batchedtensor(t) for t in args)
        if not batched or kwargs:
            return func(*args, **kwargs)
        if func is torch.baddbmm and len(args) == 3:
            return (_seeds_baddbmm if self.each_seed else _stacked_baddbmm)(*args)
        if self.each_seed and func is torch.nn.functional.linear:
            return _seeds_linear(*args, *([None] if len(args) == 2 else []))
        if self.each_seed and func in (torch.matmul, torch.Tensor.__matmul__):
            return _seeds_matmul(*args)
        return func(*args, **kwargs)


class SeedBatchError(ValueError):
    """A method or setting that cannot be trained as a batch of seeds; the message names the fix."""


class _Bound(nn.Module):
    """A seed's networks as one module, for ``functional_call``: ``forward(fn, *args)`` runs ``fn`` while
    the networks hold the parameters given to ``functional_call``."""

    def __init__(self, agent: SACAgent) -> None:
        super().__init__()
        self.nets = agent.nets
        self.critic_target = agent.critic_target
        self.encoder_target = agent.encoder_target

    def forward(self, fn: Callable[..., Any], *args: Any) -> Any:
        return fn(*args)


@dataclass(frozen=True)
class BatchRefusal:
    """Why the seeds of a method or setting cannot train as one batch, and what to do instead."""

    why: str
    fix: str

    def __str__(self) -> str:
        return f"{self.why}: {self.fix}"


def batch_refusal(config: SACConfig, gradient: GradientRule) -> BatchRefusal | None:
    """Why the batched update cannot run the seeds of ``config`` (an agent config whose gradient rule is
    ``gradient``) exactly as alone, or None when it can."""
    if config.compile_mode is not None:
        return BatchRefusal(
            f"--seeds runs the networks under torch.func.vmap, which compile_mode={config.compile_mode!r} "
            "does not support here",
            "drop --set compile_mode, or train the seeds as separate runs",
        )
    if not (_has_objective(gradient) or _weights_tasks(gradient)):
        return BatchRefusal(
            f"{config.name}'s gradient rule ({type(gradient).__name__}) is neither the gradient of one "
            "objective per seed nor a weighted sum of per-task gradients, so its seeds cannot share "
            "one backward",
            "train them as separate runs (without --seeds)",
        )
    if _weights_tasks(gradient) and not _has_objective(gradient) and config.batch_sampling != "per_task":
        return BatchRefusal(
            f"{config.name} needs batch_sampling=per_task, with --seeds or alone (its gradient rule "
            "weights the gradients of task groups of equal size)",
            "drop --set batch_sampling",
        )
    if config.name == "sac-single" and config.batch_sampling != "per_task":
        return BatchRefusal(
            "sac-single with --seeds needs batch_sampling=per_task (its per-task networks sort each "
            "seed's batch by task, which the seeds can share only when every batch has the same tasks)",
            "drop --set batch_sampling",
        )
    return None


def _has_objective(gradient: GradientRule) -> bool:
    return type(gradient).objective is not GradientRule.objective


def _weights_tasks(gradient: GradientRule) -> bool:
    return type(gradient).task_weights is not GradientRule.task_weights


def check_batchable(agent: SACAgent) -> None:
    """Refuse a method or setting the batched update cannot run exactly (:class:`SeedBatchError`)."""
    refusal = batch_refusal(agent.config, agent.gradient)
    if refusal is not None:
        raise SeedBatchError(str(refusal))


class _SeedAdam:
    """One optimizer step for every seed: ``zero_grad`` and ``step`` as a ``torch.optim.Optimizer``'s.
    Gradients arrive on the stacked tensors; with ``own`` (each seed's parameter views, the CPU path)
    they are handed to the views before the inner Adam, which steps those, runs."""

    def __init__(
        self, inner: torch.optim.Adam, stacked: list[torch.Tensor], own: list[list[torch.Tensor]] | None
    ) -> None:
        self.inner, self.stacked, self.own = inner, stacked, own

    def zero_grad(self, set_to_none: bool = True) -> None:
        for s in self.stacked:
            s.grad = None

    def step(self) -> None:
        if self.own is None:
            self.inner.step()
            return
        for k, params in enumerate(self.own):
            for p, s in zip(params, self.stacked):
                p.grad = None if s.grad is None else s.grad[k]
        self.inner.step()
        for params in self.own:
            for p in params:
                p.grad = None


class SeedBatch:
    """The agents of K seeds (built as for K separate runs, same method and config) trained as one.

    Construction stacks the agents' current state (fresh or restored from checkpoints) and turns every
    agent's tensors into views of the stacks; from then on :meth:`update` and :meth:`act` serve all
    seeds, and each agent keeps serving its own seed (evaluation, ``state_dict``)."""

    def __init__(self, agents: Sequence[SACAgent], each_seed: bool | None = None) -> None:
        if not agents:
            raise ValueError("SeedBatch needs at least one agent")
        self.agents = list(agents)
        self.k = len(agents)
        self.template = template = agents[0]
        for agent in agents:
            check_batchable(agent)
            if agent.config != template.config or agent.device != template.device:
                raise ValueError("the seeds of a batch must share their method, config and device")
        # the row-partitioned minimum is an autograd.Function without a vmap rule; its values are the
        # plain minimum's and its gradient the same exact zeros and rows (agents.common.nets)
        template.argmin_backward = False
        self.device = template.device
        self.config = template.config
        self.bound = [_Bound(agent) for agent in agents]
        names = dict(self.bound[0].named_parameters())
        self.params: dict[str, torch.Tensor] = {}
        """Parameter name (of :class:`_Bound`) -> ``(K, ...)`` leaf tensor."""
        for name, p in names.items():
            self.params[name] = self._stack(name, [dict(b.named_parameters())[name] for b in self.bound], p)
        self.buffers = {
            name: self._stack(name, [dict(b.named_buffers())[name] for b in self.bound], None)
            for name, _ in self.bound[0].named_buffers()
        }
        self.log_alpha = self._stack("log_alpha", [a.log_alpha for a in agents], template.log_alpha)
        self.each_seed = self.device.type == "cpu" if each_seed is None else each_seed
        """Run each seed's products, Adam and Polyak steps on its own tensors (by default on the CPU: bit
        for bit the seed's run alone), or all seeds' at once (by default on a GPU, where batching is what
        makes seeds cheap; ``each_seed=False`` runs that path on the CPU too, as its test does)."""
        name_of = {id(p): n for n, p in names.items()}
        name_of[id(template.log_alpha)] = "log_alpha"
        self.optimizers = {
            key: self._stack_optimizer(key, opt, name_of) for key, opt in template.optimizers.items()
        }
        self.trains = {
            key: tuple(name_of[id(p)] for g in opt.param_groups for p in g["params"])
            for key, opt in template.optimizers.items()
        }
        """Which stacked parameters each optimizer steps (what each loss trains), in its order."""
        self.per_task = not _has_objective(template.gradient)
        """Whether the gradient rule weights per-task gradients (PCGrad) rather than taking one
        objective's gradient: on the stacked path its task axis nests inside the seed axis; on the CPU
        path each seed takes its own update."""
        enc, crit = "nets.encoder.", "nets.critic."
        if self.each_seed:  # one foreach call over every seed's own tensors
            self._critic_pairs = tuple(sum((list(a._critic_pairs[i]) for a in agents), []) for i in (0, 1))
            self._encoder_pairs = tuple(sum((list(a._encoder_pairs[i]) for a in agents), []) for i in (0, 1))
        else:
            self._critic_pairs = self._pairs("critic_target.", crit)
            self._encoder_pairs = self._pairs("encoder_target.", enc)
        self.num_updates = template.num_updates
        self.vmapped_act = not self.each_seed
        """Whether :meth:`act` runs all seeds in one vmapped forward (on a GPU) or each seed's own ``act``."""

    # -- stacking -----------------------------------------------------------------------------------
    def _stack(self, name: str, tensors: Sequence[torch.Tensor], like: torch.Tensor | None) -> torch.Tensor:
        """One ``(K, ...)`` tensor of the seeds' ``tensors``, each of which becomes a view of its row."""
        stacked = torch.stack([t.detach() for t in tensors])
        if like is not None and like.requires_grad:
            stacked.requires_grad_(True)
        for k, t in enumerate(tensors):
            t.data = stacked.data[k]
        return stacked

    def _stack_optimizer(self, key: str, opt: torch.optim.Optimizer, name_of: dict[int, str]) -> _SeedAdam:
        """The seeds' ``key`` Adam as one: its moments stacked from the seeds' own (zeros for fresh
        ones) and linked back into each seed's optimizer as views (so that a seed's ``state_dict`` is its
        own). On the CPU one Adam over every seed's own parameter views, each seed with its own step
        counts: the fused kernel then runs on each seed's tensors as alone (on stacked tensors its vector
        and scalar paths would split the elements otherwise). Elsewhere one Adam over the stacked
        tensors."""
        group = opt.param_groups[0]
        if len(opt.param_groups) != 1 or not isinstance(opt, torch.optim.Adam):
            raise SeedBatchError(f"the {key} optimizer is not a single-group Adam")
        settings = {
            k: group[k] for k in ("lr", "betas", "eps", "weight_decay", "amsgrad", "fused", "foreach")
        }
        names = [name_of[id(p)] for p in group["params"]]
        stacked = [self.log_alpha if n == "log_alpha" else self.params[n] for n in names]
        seeds_opt = [a.optimizers[key] for a in self.agents]
        own = [o.param_groups[0]["params"] for o in seeds_opt]
        states: dict[torch.Tensor, dict[str, Any]] = {}
        for i, s in enumerate(stacked):
            saved = [o.state.get(params[i], {}) for o, params in zip(seeds_opt, own)]
            if any(bool(st) != bool(saved[0]) for st in saved):
                raise ValueError(f"the seeds' {key} optimizers are at different steps")
            if saved[0]:
                step = saved[0]["step"].clone()
                moments = {m: torch.stack([st[m] for st in saved]) for m in ("exp_avg", "exp_avg_sq")}
            else:  # what Adam's first step would create
                on = s.device if group["fused"] else torch.device("cpu")
                step = torch.zeros((), dtype=torch.float32, device=on)
                moments = {m: torch.zeros_like(s) for m in ("exp_avg", "exp_avg_sq")}
            states[s] = {"step": step, **moments}
            for k, (o, params) in enumerate(zip(seeds_opt, own)):
                seed_step = step.clone() if self.each_seed else step
                o.state[params[i]] = {"step": seed_step, **{m: v[k] for m, v in moments.items()}}
        if self.each_seed:
            views = [p for params in own for p in params]
            inner = torch.optim.Adam(views, **settings)
            for o, params in zip(seeds_opt, own):
                for p in params:
                    inner.state[p] = o.state[p]
        else:
            inner = torch.optim.Adam(stacked, **settings)
            for s in stacked:
                inner.state[s] = states[s]
        return _SeedAdam(inner, stacked, own if self.each_seed else None)

    def _pairs(self, target: str, online: str) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        keys = [n for n in self.params if n.startswith(target)]
        return [self.params[n] for n in keys], [self.params[online + n[len(target) :]] for n in keys]

    # -- running the networks -------------------------------------------------------------------------
    def _vmap(
        self,
        fn: Callable[..., Any],
        trained: Sequence[str],
        args: Sequence[Any],
        dims: Sequence[Any],
    ) -> Any:
        """``fn(*args)`` for every seed at once, each on its own parameters (those in ``trained`` keep
        their gradient, the others are detached). ``dims``: each argument's seed axis (0, ``None``
        for shared, or a dict of them)."""
        params = {n: (p if n in trained else p.detach()) for n, p in self.params.items()}
        bound = self.bound[0]

        def one(p: dict[str, torch.Tensor], b: dict[str, torch.Tensor], *a: Any) -> Any:
            # Every tensor once, by its first name. A module shared by two networks (care-mtrl's context
            # encoder, read by the encoder and by its target) is one object, so swapping its tensors
            # under one name swaps them for both. torch's tie_weights would swap the second name as
            # well and then restore the two in the order it swapped them, which leaves the second
            # holding the vmapped tensor (escaped from vmap, it breaks the seed's state_dict).
            return torch.func.functional_call(bound, (p, b), (fn, *a), strict=False, tie_weights=False)

        with _SeedKernels(each_seed=self.each_seed):
            return torch.func.vmap(one, in_dims=(0, 0, *dims))(params, self.buffers, *args)

    def stack_obs(self, obs: Sequence[dict[str, Any]], shared: bool) -> tuple[dict[str, Any], dict[str, Any]]:
        """The seeds' observation dicts as one dict of ``(K, ...)`` tensors and its vmap axes; with
        ``shared``, the context keys (:data:`CONTEXT_KEYS`) are seed 0's, passed once."""
        out, dims = {}, {}
        for key in obs[0]:
            if shared and key in CONTEXT_KEYS:
                out[key], dims[key] = obs[0][key], None
            else:
                out[key], dims[key] = torch.stack([o[key] for o in obs]), 0
        return out, dims

    def _noise(self, shape: tuple[int, ...]) -> torch.Tensor:
        """Each seed's policy noise from its own generator, as its agent alone would draw it."""
        return torch.stack(
            [torch.randn(shape, generator=a.generator, device=self.device) for a in self.agents]
        )

    # -- acting ---------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: Sequence[dict[str, np.ndarray]]) -> list[np.ndarray]:
        """Each seed's exploration actions (``SACAgent.act(obs[k], deterministic=False)``): on a GPU one
        vmapped forward for all seeds; on the CPU each seed's own ``act``, a few rows each, whose
        element-wise kernels then split their work as alone (a batched call would put other seeds' rows
        on the CPU kernels' scalar tail path, changing the last bit of some tanh and exp values)."""
        if not self.vmapped_act:
            return [agent.act(o, deterministic=False) for agent, o in zip(self.agents, obs)]
        a = self.template
        tensors = [a.obs_to_tensors(o) for o in obs]
        shared = all(
            all(
                np.array_equal(np.asarray(o[key]), np.asarray(obs[0][key]))
                for key in CONTEXT_KEYS
                if key in o
            )
            for o in obs
        )
        x, dims = self.stack_obs(tensors, shared)

        def policy(o: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
            return a.actor(a.actor_encoder(o), o["task_id"])

        mean, log_std = self._vmap(policy, (), (x,), (dims,))
        action, _ = squashed_gaussian(mean, log_std, self._noise(tuple(mean.shape[1:])))
        out = (action * a._action_scale + a._action_bias).cpu().numpy().astype(np.float32)
        return list(out)

    # -- learning -------------------------------------------------------------------------------------
    def _objective(self, losses: torch.Tensor, task: torch.Tensor, shared: bool) -> torch.Tensor:
        """The sum over seeds of each seed's gradient-rule objective of its ``(B,)`` losses."""
        terms = [
            a.gradient.objective(losses[k], task if shared else task[k]) for k, a in enumerate(self.agents)
        ]
        return torch.stack(terms).sum()

    def _backward(
        self, fn: Callable[..., Any], key: str, x: dict[str, Any], x_dims: dict[str, Any], task: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Every seed's loss ``fn`` on its inputs ``x`` and its gradients, as its gradient rule takes them,
        on the parameters the ``key`` optimizer steps (and on the inputs that require grad)."""
        if not self.per_task:
            losses, out = self._vmap(fn, self.trains[key], (x,), (x_dims,))
            self._objective(losses, task, x_dims["task"] is None).backward()
            return losses, out
        n = task_groups(task)  # one layout for every seed (batch_refusal: stratified batches)
        names = self.trains[key]
        wanted = {k: v.detach() for k, v in x.items() if isinstance(v, torch.Tensor) and v.requires_grad}
        rest = {k: v for k, v in x.items() if k not in wanted}
        trained = {name: self.params[name].detach() for name in names}
        frozen = {name: p.detach() for name, p in self.params.items() if name not in trained}
        bound = self.bound[0]

        def one(tp: Params, fp: Params, b: Params, w: Params, r: dict[str, Any]) -> Any:
            def loss(p: Params, inputs: dict[str, Any]) -> Any:
                return torch.func.functional_call(
                    bound, ({**fp, **p}, b), (fn, inputs), strict=False, tie_weights=False
                )

            return task_gradients(loss, tp, w, r, n)

        dims = ({k: x_dims[k] for k in wanted}, {k: x_dims[k] for k in rest})
        # vmap's own rules here (the seed kernels' ops have no rule for torch.func.grad): the stacked
        # path's products, which this path is (the CPU's takes each seed's own update instead)
        g_params, g_wanted, losses, out = torch.func.vmap(one, in_dims=(0, 0, 0, *dims))(
            trained, frozen, self.buffers, wanted, rest
        )
        grads = [g_params[name].reshape(self.k, n, -1).float() for name in names]
        gram = sum(g @ g.transpose(1, 2) for g in grads)
        rules = [a.gradient for a in self.agents]
        weights = type(rules[0]).seeds_task_weights(rules, gram)
        for name, g in zip(names, grads):
            p = self.params[name]
            accumulate_grad(p, (weights.unsqueeze(1) @ g).view_as(p).to(p.dtype))
        for k, g in g_wanted.items():  # d mean / d x_s = (1 / n) d mean_t / d x_s, per seed
            accumulate_grad(x[k], (g / n).reshape(x[k].shape))
        return losses, out

    def update(self, batches: Sequence[Batch]) -> list[dict[str, torch.Tensor]]:
        """One SAC step of every seed on its own batch (``SACAgent.update(batches[k])`` for each k);
        returns each seed's metrics."""
        if self.per_task and self.each_seed:  # each seed's own update, in turn
            metrics = [agent.update(b) for agent, b in zip(self.agents, batches)]
            self.num_updates = self.agents[0].num_updates
            return metrics
        a, cfg = self.template, self.config
        shared = cfg.batch_sampling == "per_task"  # stratified batches: every seed's tasks in one order
        obs, dims = self.stack_obs([b.obs for b in batches], shared)
        next_obs, _ = self.stack_obs([b.next_obs for b in batches], shared)
        task, t_dim = obs["task_id"], dims["task_id"]
        reward, done = torch.stack([b.reward for b in batches]), torch.stack([b.done for b in batches])
        action = torch.stack([b.action for b in batches])
        n = batches[0].action.shape[0]
        opt = self.optimizers
        enc_opt = opt.get("encoder")
        joint = enc_opt is not None

        # the temperatures are a few numbers per seed: a loop keeps each seed's exp() the kernel call
        # it is alone (a CPU kernel computes its tail elements by a scalar path)
        alpha = torch.stack(
            [la.exp()[task if shared else task[k]] for k, la in enumerate(self.log_alpha.detach())]
        )
        next_noise = self._noise((n, a.spec.action_dim))

        def target_fn(o: dict[str, torch.Tensor], noise: torch.Tensor, r, d, al, t) -> torch.Tensor:
            mean, log_std = a.actor(a.actor_encoder(o), t)
            next_action, next_log_prob = squashed_gaussian(mean, log_std, noise, cfg.squash_log_det)
            next_q = a.critic_target(a.encoder_target(o), next_action, t)
            return soft_q_target(r, d, next_q, next_log_prob, al, cfg.discount, cfg.reward_scale)

        def encode(o: dict[str, torch.Tensor]) -> torch.Tensor:
            return a.encoder(o)

        with a._autocast():
            with torch.no_grad():
                target = self._vmap(
                    target_fn,
                    (),
                    (next_obs, next_noise, reward, done, alpha, task),
                    (dims, 0, 0, 0, 0, t_dim),
                )
            z = (
                self._vmap(encode, self.trains.get("encoder", ()), (obs,), (dims,))
                if a.shared_encoder
                else None
            )
        z_grad = {loss: joint and a.encoder.trained_by(loss) for loss in LOSSES}
        x: dict[str, Any] = {"action": a._normalise_action(action), "target": target, "task": task}
        x_dims: dict[str, Any] = {"action": 0, "target": 0, "task": t_dim}
        if z is None:
            x["obs"], x_dims["obs"] = obs, dims
        elif z_grad["critic"]:
            x["z"] = z.detach().requires_grad_()
        else:
            x["z"] = z.detach() if joint else z
        x_dims.setdefault("z", 0)
        x_dims = {k: x_dims[k] for k in x}

        def critic_fn(inputs: dict[str, Any]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
            return a._critic_loss(inputs)

        opt["critic"].zero_grad(set_to_none=True)
        loss_q, out = self._backward(critic_fn, "critic", x, x_dims, task)
        opt["critic"].step()
        grad_z = a.encoder.route(x["z"].grad, "critic") if z_grad["critic"] else None
        metrics: list[dict[str, torch.Tensor]] = [
            {
                "critic_loss": loss_q[k].detach().mean(),
                "q_mean": out["q"][k].detach().mean(),
                "target_q": target[k].mean(),
            }
            for k in range(self.k)
        ]

        if self.num_updates % cfg.actor_update_freq == 0:
            noise = self._noise((n, a.spec.action_dim))
            x = {"z_critic": out["z"].detach(), "noise": noise, "alpha": alpha, "task": task}
            x_dims = {"z_critic": 0, "noise": 0, "alpha": 0, "task": t_dim}
            if z is None:
                x["obs"], x_dims["obs"] = obs, dims
            else:
                x["z"] = z.detach().requires_grad_() if z_grad["actor"] else z.detach()
                x_dims["z"] = 0

            def actor_fn(inputs: dict[str, Any]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
                return a._actor_loss(inputs)

            opt["actor"].zero_grad(set_to_none=True)
            loss_pi, out = self._backward(actor_fn, "actor", x, x_dims, task)
            opt["actor"].step()
            if z_grad["actor"]:
                g = a.encoder.route(x["z"].grad, "actor")
                if g is not None:
                    grad_z = g if grad_z is None else grad_z + g
            log_prob = out["log_prob"]

            opt["alpha"].zero_grad(set_to_none=True)
            loss_alpha = torch.stack(
                [
                    temperature_loss(
                        self.log_alpha[k][task if shared else task[k]], log_prob[k], a.target_entropy
                    )
                    for k in range(self.k)
                ]
            )
            loss_alpha.sum().backward()
            opt["alpha"].step()
            for k, m in enumerate(metrics):
                m.update(
                    actor_loss=loss_pi[k].detach().mean(),
                    alpha_loss=loss_alpha[k].detach(),
                    entropy=-log_prob[k].detach().mean(),
                    alpha_mean=alpha[k].mean(),
                )

        polyak = (cfg.tau, a.encoder_tau) if self.num_updates % cfg.critic_target_update_freq == 0 else None
        finish_update(enc_opt, z, grad_z, polyak, self._critic_pairs, self._encoder_pairs)
        self.num_updates += 1
        for agent in self.agents:
            agent.num_updates = self.num_updates
        return [{k: v.detach().float() for k, v in m.items()} for m in metrics]


def detached_state(agent: SACAgent) -> dict[str, Any]:
    """``agent.state_dict()`` with every tensor copied out of the stacks (a saved view would carry its
    whole ``(K, ...)`` storage into the checkpoint)."""
    return _clone(agent.state_dict())


def _clone(value: Any) -> Any:
    if isinstance(value, torch.Tensor):
        return value.detach().clone()
    if isinstance(value, dict):
        return {k: _clone(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_clone(v) for v in value)
    return value
