"""The SAC core: twin Q functions with target copies, a tanh-Gaussian actor and one learned
temperature per task ("disentangled" alpha), trained on stratified per-task batches.

The update reads like SAC's pseudocode (critic step, actor and temperature step, Polyak step). What
the networks see, the networks themselves and how losses become gradients are the method's
:class:`~agents.sac.parts.Parts` (multi-task SAC, CARE, the baselines), built by
:func:`agents.registry.make_agent`; this module does not know which method it runs.
"""

from __future__ import annotations

import contextlib
import copy
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from agents.common.buffer import Batch
from agents.common.device import fast_bf16, keep_freed_memory, resolve_device
from agents.common.nets import init_weights
from agents.common.spaces import ObsSpec, obs_spec
from agents.sac.config import SACConfig
from agents.sac.losses import actor_loss, critic_loss, soft_q_target, squashed_gaussian, temperature_loss
from agents.sac.networks import TwinCritic
from agents.sac.parts import LOSSES, Loss, MeanGradient, Parts

FUSED_ADAM_DEVICES = ("cpu", "cuda")
"""Devices whose Adam steps use torch's fused kernel (one pass over each parameter, about 3x faster than
``foreach`` on the CPU at these sizes); elsewhere ``foreach``."""


def _keep_adam_kernel(opt: torch.optim.Optimizer, kernel: dict[str, bool]) -> None:
    """After ``opt.load_state_dict``: a checkpoint's param groups bring the kernel flags they were saved
    with (checkpoints before the fused kernel say ``foreach``); put back this agent's and keep the
    ``step`` counters where that kernel wants them (float32 on the parameter's device when fused). The
    state's values are the same for both kernels."""
    fused = bool(kernel.get("fused"))
    for group in opt.param_groups:
        group["fused"], group["foreach"] = (True, None) if fused else (None, True)
        for p in group["params"]:
            st = opt.state.get(p)
            if fused and st and "step" in st:
                st["step"] = st["step"].to(dtype=torch.float32, device=p.device)


def metric_floats(metrics: dict[str, torch.Tensor]) -> dict[str, float]:
    """:meth:`SACAgent.update`'s metrics as Python floats (one device-to-host copy for all of them)."""
    names = list(metrics)
    return dict(zip(names, torch.stack([metrics[k] for k in names]).tolist())) if names else {}


def finish_update(
    enc_opt: torch.optim.Optimizer | None,
    z: torch.Tensor | None,
    grad_z: torch.Tensor | None,
    polyak: tuple[float, float] | None,
    critic_pairs: tuple[list[torch.Tensor], list[torch.Tensor]],
    encoder_pairs: tuple[list[torch.Tensor], list[torch.Tensor]],
) -> None:
    """The end of an update: the shared encoder's one backward of the routed gradients ``grad_z`` and its
    step, then, when ``polyak`` gives ``(tau, encoder_tau)``, the Polyak step of the ``(targets, online)``
    parameter pairs (an agent's own, or a seed batch's stacked ones)."""
    if enc_opt is not None and grad_z is not None and z is not None:
        enc_opt.zero_grad(set_to_none=True)
        z.backward(grad_z.to(z.dtype))
        enc_opt.step()
    if polyak is not None:
        with torch.no_grad():
            torch._foreach_lerp_(*critic_pairs, polyak[0])
            if encoder_pairs[0]:
                torch._foreach_lerp_(*encoder_pairs, polyak[1])


class SACAgent:
    """Multi-task SAC on a method's parts.

    Args:
        config: the hyperparameters (a :class:`SACConfig` or a method's subclass).
        observation_space, action_space: a bcmdp env's spaces (single or batched).
        build: ``build(spec, config) -> Parts``, the method's parts (see :mod:`agents.sac.parts`).
        device: ``"auto"`` (CUDA when present), ``"cpu"``, ``"cuda:0"``, ...
        seed: seeds network initialisation and the policy-noise generator (no global RNG is used).

    Public API: :meth:`act`, :meth:`update`, :meth:`state_dict`, :meth:`load_state_dict`,
    :attr:`config`, :attr:`spec`, :attr:`device`, :attr:`encoder`, :attr:`num_updates`,
    :meth:`temperatures`.
    """

    def __init__(
        self,
        config: SACConfig,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        build: Callable[[ObsSpec, SACConfig], Parts],
        device: str | torch.device = "auto",
        seed: int = 0,
    ) -> None:
        self.config = config
        self.spec = obs_spec(observation_space, action_space)
        self.device = resolve_device(device)
        self.bf16 = fast_bf16(self.device) if config.bf16 is None else bool(config.bf16)
        """Whether updates run under bf16 autocast (``config.bf16``, resolved for this device)."""
        if self.device.type == "cpu":
            keep_freed_memory()  # process-wide: the update's buffers are reused, not faulted in again
            if config.num_threads is not None:
                torch.set_num_threads(config.num_threads)
        init_gen = torch.Generator().manual_seed(seed)
        self.generator = torch.Generator(device=self.device).manual_seed(seed + 1)

        parts = build(self.spec, config)
        self.encoder = parts.encoder
        self.shared_encoder = parts.actor_encoder is None
        """Actor and critics read the same encoder."""
        self.actor_encoder = self.encoder if self.shared_encoder else parts.actor_encoder
        self.actor, self.critic = parts.actor, parts.critic
        self.gradient = parts.gradient or MeanGradient()
        self.gradient.seed(seed + 2)
        self.argmin_backward = (
            self.device.type == "cpu" and config.compile_mode is None and not self.gradient.transforms_loss
        )
        """The actor's loss back-propagates each sample through its minimising critic only
        (:meth:`TwinCritic.min_q`): on the CPU, in eager mode, under a gradient rule without transforms."""
        nets: dict[str, nn.Module] = {"encoder": self.encoder, "actor": self.actor, "critic": self.critic}
        if not self.shared_encoder:
            nets["actor_encoder"] = self.actor_encoder
        self.nets = nn.ModuleDict(nets)
        init_weights(self.nets, config.init, generator=init_gen)
        self.nets.to(self.device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.encoder_target = self.encoder.target_copy()
        online = dict(self.encoder.named_parameters())
        # the target's own parameters, each with its online one (a parameter it shares is the online one)
        target_own = [(t, online[n]) for n, t in self.encoder_target.named_parameters() if t is not online[n]]
        for t, _ in target_own:
            t.requires_grad_(False)
        if config.compile_mode is not None:
            # in place: the modules (and their state_dict keys) stay what they are
            for module in (*self.nets.values(), self.critic_target, self.encoder_target):
                module.compile(mode=config.compile_mode, dynamic=False)
        self.log_alpha = nn.Parameter(
            torch.full((self.spec.n_tasks,), math.log(config.init_temperature), device=self.device)
        )
        self.target_entropy = (
            float(-self.spec.action_dim) if config.target_entropy is None else float(config.target_entropy)
        )
        low = torch.tensor(self.spec.action_low, device=self.device)
        high = torch.tensor(self.spec.action_high, device=self.device)
        self._action_scale, self._action_bias = (high - low) / 2, (high + low) / 2

        enc_params = list(self.encoder.parameters())
        critic_params = list(self.critic.parameters())
        actor_params = list(self.actor.parameters())
        if not self.shared_encoder:
            critic_params += enc_params
            # what no loss may train (an actor encoder's frozen attention) is in no optimiser
            actor_params += [p for p in self.actor_encoder.parameters() if p.requires_grad]
        adam = {"fused": True} if self.device.type in FUSED_ADAM_DEVICES else {"foreach": True}
        # what each loss trains (a separate encoder stack belongs to its loss)
        self._trains = {
            "critic": self.critic if self.shared_encoder else nn.ModuleList([self.critic, self.encoder]),
            "actor": self.actor if self.shared_encoder else nn.ModuleList([self.actor, self.actor_encoder]),
        }
        self.optimizers: dict[str, torch.optim.Optimizer] = {
            "critic": torch.optim.Adam(critic_params, lr=config.critic_lr, betas=config.critic_betas, **adam),
            "actor": torch.optim.Adam(actor_params, lr=config.actor_lr, betas=config.actor_betas, **adam),
            "alpha": torch.optim.Adam([self.log_alpha], lr=config.alpha_lr, betas=config.alpha_betas, **adam),
        }
        if self.shared_encoder and enc_params:
            # a shared encoder takes one step per update on the routed gradients of both losses
            self.optimizers["encoder"] = torch.optim.Adam(
                enc_params, lr=config.critic_lr, betas=config.critic_betas, **adam
            )
        self._adam = adam
        self._critic_pairs = (list(self.critic_target.parameters()), list(self.critic.parameters()))
        self._encoder_pairs = ([t for t, _ in target_own], [o for _, o in target_own])
        self.encoder_tau = config.tau if config.encoder_tau is None else config.encoder_tau
        self.num_updates = 0

    # -- acting -----------------------------------------------------------------------------------
    def _autocast(self):
        if not self.bf16:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=torch.bfloat16)

    def obs_to_tensors(self, obs: dict[str, Any]) -> dict[str, torch.Tensor]:
        """A batched numpy observation dict as tensors on the agent's device (float32 / int64)."""
        out = {
            "observation": torch.as_tensor(np.asarray(obs["observation"]), dtype=torch.float32),
            "task_id": torch.as_tensor(np.asarray(obs["task_id"]), dtype=torch.int64),
        }
        if "embedding" in obs:
            out["embedding"] = torch.as_tensor(np.asarray(obs["embedding"]), dtype=torch.float32)
        return {k: v.to(self.device) for k, v in out.items()}

    def _policy(self, z: torch.Tensor, task: torch.Tensor, deterministic: bool = False):
        mean, log_std = self.actor(z, task)
        if deterministic:
            return torch.tanh(mean), None
        noise = torch.randn(mean.shape, generator=self.generator, device=mean.device, dtype=mean.dtype)
        return squashed_gaussian(mean, log_std, noise, self.config.squash_log_det)

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray], deterministic: bool = False) -> np.ndarray:
        """Actions for a batched observation dict: ``(N, |A|)`` float32 in the action space's bounds.
        ``deterministic`` takes the tanh of the mean (evaluation), otherwise samples (exploration)."""
        t = self.obs_to_tensors(obs)
        action, _ = self._policy(self.actor_encoder(t), t["task_id"], deterministic)
        return (action * self._action_scale + self._action_bias).cpu().numpy().astype(np.float32)

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Deterministic actions: the agent is a callable policy (bcmdp's ``Policy`` shape)."""
        return self.act(obs, deterministic=True)

    def temperatures(self) -> np.ndarray:
        """Per-task temperature alpha, ``(n_tasks,)``."""
        return self.log_alpha.detach().exp().cpu().numpy()

    # -- learning ---------------------------------------------------------------------------------
    def _normalise_action(self, action: torch.Tensor) -> torch.Tensor:
        return (action - self._action_bias) / self._action_scale

    def _critic_loss(self, x: dict[str, Any]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Per-sample ``J_Q`` terms; ``x`` holds ``z`` (a shared encoder's output) or ``obs`` (for the
        critic's own encoder), ``action`` (normalised), ``target`` and ``task``."""
        with self._autocast():
            z = x["z"] if "z" in x else self.encoder(x["obs"])
            q = self.critic(z, x["action"], x["task"])
            return critic_loss(q, x["target"], per_sample=True), {"q": q.transpose(0, 1), "z": z}

    def _actor_loss(self, x: dict[str, Any]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Per-sample ``J_pi`` terms with the critics read on ``z_critic``; ``x`` holds ``z`` or ``obs``
        (for the actor's own encoder), ``z_critic``, the policy ``noise``, ``alpha`` and ``task``."""
        with self._autocast():
            z = x["z"] if "z" in x else self.actor_encoder(x["obs"])
            mean, log_std = self.actor(z, x["task"])
            action, log_prob = squashed_gaussian(mean, log_std, x["noise"], self.config.squash_log_det)
            q_pi = self._min_q(x["z_critic"], action, x["task"])
            return actor_loss(log_prob, q_pi, x["alpha"], per_sample=True), {"log_prob": log_prob}

    def _min_q(self, z: torch.Tensor, action: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        if self.argmin_backward and isinstance(self.critic, TwinCritic):
            return self.critic.min_q(z, action, task)
        return self.critic(z, action, task).min(dim=0).values

    def _backward(self, name: str, x: dict[str, Any], task: torch.Tensor):
        """The gradients of loss ``name`` on inputs ``x``, by the method's gradient rule."""
        fn = self._critic_loss if name == "critic" else self._actor_loss
        return self.gradient.backward(Loss(name, fn, x, self._trains[name], task))

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One SAC step on a sampled batch: critic, then (every ``actor_update_freq``) actor and per-task
        temperature, then (every ``critic_target_update_freq``) the Polyak step of the targets.
        Returns scalar metrics as 0-d float32 tensors on the agent's device, so that an update never
        waits for the device (``float(m)`` or :func:`metric_floats` when they are needed).

        Each loss reaches the method's gradient rule as a function of per-sample inputs
        (:class:`~agents.sac.parts.Loss`). A shared encoder with parameters (CARE's default) is run once
        on ``obs``; each loss's gradient with respect to its output ``z`` is routed
        (:meth:`Encoder.route`) and the sum is back-propagated through the encoder once, so the encoder
        takes one Adam step on ``J_Q + J_pi`` (the paper's ``J_C``) per update."""
        cfg = self.config
        if cfg.compile_mode == "reduce-overhead":
            torch.compiler.cudagraph_mark_step_begin()  # the last update's graph outputs may be reused
        obs, next_obs, task = batch.obs, batch.next_obs, batch.obs["task_id"]
        alpha = self.log_alpha.detach().exp()[task]
        opt = self.optimizers
        enc_opt = opt.get("encoder")
        joint = enc_opt is not None

        # critic: J_Q against the soft Bellman target of the target critics
        with self._autocast():
            with torch.no_grad():
                next_action, next_log_prob = self._policy(self.actor_encoder(next_obs), task)
                next_q = self.critic_target(self.encoder_target(next_obs), next_action, task)
                target = soft_q_target(
                    batch.reward, batch.done, next_q, next_log_prob, alpha, cfg.discount, cfg.reward_scale
                )
            z = self.encoder(obs) if self.shared_encoder else None
        # d loss / d z only for the losses that train the shared encoder (a detached z costs nothing)
        z_grad = {loss: joint and self.encoder.trained_by(loss) for loss in LOSSES}
        x: dict[str, Any] = {"action": self._normalise_action(batch.action), "target": target, "task": task}
        if z is None:
            x["obs"] = obs
        elif z_grad["critic"]:
            x["z"] = z.detach().requires_grad_()
        else:
            x["z"] = z.detach() if joint else z
        opt["critic"].zero_grad(set_to_none=True)
        loss_q, out = self._backward("critic", x, task)
        opt["critic"].step()
        grad_z = self.encoder.route(x["z"].grad, "critic") if z_grad["critic"] else None
        metrics = {"critic_loss": loss_q.detach().mean(), "q_mean": out["q"].detach().mean()}
        metrics["target_q"] = target.mean()

        # actor and temperature: J_pi with the critics frozen, then J(alpha) per task
        if self.num_updates % cfg.actor_update_freq == 0:
            noise = torch.randn(
                (len(task), self.spec.action_dim), generator=self.generator, device=self.device
            )
            x = {"z_critic": out["z"].detach(), "noise": noise, "alpha": alpha, "task": task}
            if z is None:
                x["obs"] = obs
            else:
                x["z"] = z.detach().requires_grad_() if z_grad["actor"] else z.detach()
            self.critic.requires_grad_(False)
            opt["actor"].zero_grad(set_to_none=True)
            loss_pi, out = self._backward("actor", x, task)
            self.critic.requires_grad_(True)
            opt["actor"].step()
            if z_grad["actor"]:
                g = self.encoder.route(x["z"].grad, "actor")
                if g is not None:
                    grad_z = g if grad_z is None else grad_z + g
            log_prob = out["log_prob"]
            loss_alpha = temperature_loss(self.log_alpha[task], log_prob, self.target_entropy)
            opt["alpha"].zero_grad(set_to_none=True)
            loss_alpha.backward()
            opt["alpha"].step()
            metrics.update(
                actor_loss=loss_pi.detach().mean(),
                alpha_loss=loss_alpha.detach(),
                entropy=-log_prob.detach().mean(),
                alpha_mean=alpha.mean(),
            )

        # the shared encoder: one backward of the routed gradients, one step; then the targets
        target_step = self.num_updates % cfg.critic_target_update_freq == 0
        polyak = (cfg.tau, self.encoder_tau) if target_step else None
        finish_update(enc_opt, z, grad_z, polyak, self._critic_pairs, self._encoder_pairs)
        self.num_updates += 1
        return {k: v.detach().float() for k, v in metrics.items()}

    # -- checkpoints ------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything for an exact resume: networks, targets, temperatures, optimiser states, the
        policy-noise generator, the gradient rule's state (its generator, if it has one) and the update
        counter. Tensors, numbers and strings only, so ``torch.load(..., weights_only=True)`` reads it."""
        return {
            "nets": self.nets.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "encoder_target": self.encoder_target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
            "generator": self.generator.get_state(),
            "gradient": self.gradient.state_dict(),
            "num_updates": self.num_updates,
            "config": self.config.to_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.nets.load_state_dict(state["nets"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.encoder_target.load_state_dict(state["encoder_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        for k, o in self.optimizers.items():
            o.load_state_dict(state["optimizers"][k])
            _keep_adam_kernel(o, self._adam)
        self.generator.set_state(state["generator"].cpu())
        self.gradient.load_state_dict(state.get("gradient", {}))
        self.num_updates = int(state["num_updates"])
