"""Names: every method, every preset, and ``make_agent``. The one place that maps a name to a config
and a config to the parts of an agent."""

from __future__ import annotations

import difflib
from typing import Any

import torch
from gymnasium import spaces

from agents import care, sac
from agents.baselines import film, pcgrad, single_task, soft_modularization, task_encoder
from agents.care import CAREConfig
from agents.sac import SACAgent, SACConfig
from agents.sac.parts import Method

METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        sac.METHOD,
        care.METHOD,
        task_encoder.METHOD,
        pcgrad.METHOD,
        soft_modularization.METHOD,
        film.METHOD,
        single_task.METHOD,
    )
}
"""Method name (a config's ``name`` field) -> its config class and parts builder."""

# Small, fast-learning settings for tests on the toy suite (not a paper setting; measured in
# docs/agents.md, the "Presets" paragraph). The toy's reward is -distance after the move, so the greedy
# step is already optimal and a short horizon (discount 0.5) loses nothing while making the critic's
# target nearly a regression of the next reward; 12 tasks multiplexed through one network need more
# width (256) and larger steps (lr 3e-3, tau 0.02) than one task; a low initial temperature (0.01)
# keeps the entropy bonus from swamping a reward whose action effect is only 0.1 per step.
_TOY = {
    "hidden_dim": 256,
    "hidden_layers": 2,
    "batch_per_task": 64,
    "init_steps": 100,
    "discount": 0.5,
    "tau": 0.02,
    "actor_lr": 3e-3,
    "critic_lr": 3e-3,
    "init_temperature": 0.01,
}

_MLP_CRITIC = {"attention": "mlp", "context_losses": ("critic",), "encoder_losses": ("critic",)}

# The released code's CARE (mtrl at e282c3f: config/agent/components/metaworld_*.yaml and the command
# in docs_src/source/pages/tutorials/baseline.rst), read from its source; docs/fidelity.md lists each
# difference from the paper's text and from bcmdp's defaults. MT10 uses its command's 4 experts; it has
# no MT50 command, so MT50 keeps the paper's 10.
RELEASED_CARE = {
    "attention": "mlp",  # moe_layer.AttentionBasedExperts: an MLP of the task encoding
    "attention_layers": 2,  # build_mlp(50, 50, k, num_layers=2)
    "mixture_mlp": False,  # MixtureofExpertsEncoder returns the weighted mean of the experts
    "context_input_relu": True,  # TaskEncoder: ReLU on the pretrained vector
    "context_projection": (100, 50),  # then Linear(768, 100), ReLU, Linear(100, 50), ReLU
    "context_layers": 2,  # then build_mlp(50, 50, 50, num_layers=2)
    "context_losses": ("critic",),  # task_encoder_cfg.losses_to_train: the critic (of the SAC losses)
    "encoder_losses": ("critic",),  # the actor reads a detached encoder
    "detach_attention_input": False,  # the yaml's should_detach_task-encoding is never read
    "actor_attention": "untrained",  # the actor's own AttentionBasedExperts, in no optimiser (sac.py)
    "target_context": "online",  # the target critic reads the online task encoder (Agent._get_target_V)
    "encoder_tau": 0.05,
    "init": "xavier_uniform",
    "log_std_bounding": "tanh",
    "squash_log_det": "floored",  # actor.py _squash: log(relu(1 - a^2) + 1e-6)
    "batch_sampling": "uniform",  # mtrl.replay_buffer: one buffer, batches drawn over all of it
    "warmup_update_burst": True,  # experiment/multitask.py: init_steps updates when learning starts
}

PRESETS: dict[str, SACConfig] = {
    # the paper's settings (appendix tables 1, 2 and 8)
    "sac-mt10": SACConfig(),
    "sac-mt50": SACConfig(),
    "care-mt10": CAREConfig.for_suite(10),
    "care-mt50": CAREConfig.for_suite(50),
    # the paper's CARE with two of the released code's choices: MLP attention, critic-only encoders
    "care-mlp-critic-mt10": CAREConfig.for_suite(10, **_MLP_CRITIC),
    "care-mlp-critic-mt50": CAREConfig.for_suite(50, **_MLP_CRITIC),
    # the CARE of the authors' released code (facebookresearch/mtrl), every difference switched over
    "care-mtrl-mt10": CAREConfig.for_suite(10, **RELEASED_CARE, n_experts=4),
    "care-mtrl-mt50": CAREConfig.for_suite(50, **RELEASED_CARE),
    # fast settings for the toy suite (tests, smoke runs)
    "sac-toy": SACConfig(**_TOY),
    "care-toy": CAREConfig(n_experts=4, mixture_mlp=False, **_TOY),
}
"""Preset name -> frozen config. Derive variants with ``PRESETS[name].replace(field=value)``. A preset
family ``NAME`` has ``NAME-toy``, ``NAME-mt10`` and ``NAME-mt50`` (see :func:`preset_for`)."""

SUITE_SIZES = ("toy", "mt10", "mt50")

# the other systems of the paper's tables: "-mt10" and "-mt50" with the paper's settings (appendix
# tables), "-toy" with the toy settings above (pcgrad keeps the toy's 2 layers; soft-mod splits the
# toy's 256 units of a layer into 4 modules of 64)
_SYSTEMS = {
    # multi-task SAC on the state alone (what the released command feeds it)
    "sac-notask": SACConfig(task_input="none"),
    "sac-te": task_encoder.TaskEncoderSACConfig(),
    "mh-sac": SACConfig(multi_head=True, task_input="none"),  # multi-headed SAC: a head per task
    "pcgrad": pcgrad.PCGradConfig(),
    "soft-mod": soft_modularization.SoftModConfig(),
    "film": film.FiLMConfig(),
    "sac-single": single_task.SingleTaskSACConfig(),
}
_TOY_CHANGES = {"pcgrad": {"hidden_layers": _TOY["hidden_layers"]}, "soft-mod": {"module_dim": 64}}
for _name, _config in _SYSTEMS.items():
    PRESETS[f"{_name}-mt10"] = PRESETS[f"{_name}-mt50"] = _config
    PRESETS[f"{_name}-toy"] = _config.replace(**{**_TOY, **_TOY_CHANGES.get(_name, {})})

# CARE's ablations and its variant with multi-headed SAC (its ablation tables; section 4.1's text), from the
# CARE preset of each size
_CARE_VARIANTS = {
    "sac-me": {"context_source": "task_id"},  # the mixture of encoders without metadata
    "sac-metadata": {"n_experts": 1},  # the context path with a single encoder
    "care-mh": {"multi_head": True},  # CARE + multi-headed SAC
}
for _name, _changes in _CARE_VARIANTS.items():
    for _size in SUITE_SIZES:
        PRESETS[f"{_name}-{_size}"] = PRESETS[f"care-{_size}"].replace(**_changes)
# each task attends uniformly over the encoders its skills and objects map to (MT10: the paper's table)
PRESETS["care-manual-mt10"] = PRESETS["care-mt10"].replace(
    attention="manual", manual_mapping="mt10", n_experts=9
)
PRESETS["care-manual-toy"] = PRESETS["care-toy"].replace(
    attention="manual", manual_mapping="toy", n_experts=7
)
for _k in (2, 10):  # k encoders
    PRESETS[f"care-k{_k}-mt10"] = PRESETS["care-mt10"].replace(n_experts=_k)
for _active in (2, 4, 6, 8):  # 10 encoders of which the top-k are active
    PRESETS[f"care-k10-top{_active}-mt10"] = PRESETS["care-mt10"].replace(n_experts=10, top_k=_active)


def get_config(name: str, **changes: Any) -> SACConfig:
    """A preset by name, with optional field changes; an unknown name lists the closest ones."""
    if name not in PRESETS:
        close = difflib.get_close_matches(name, PRESETS, n=3)
        hint = f" Did you mean {', '.join(map(repr, close))}?" if close else ""
        raise KeyError(f"unknown agent preset {name!r}.{hint} Known: {', '.join(PRESETS)}")
    return PRESETS[name].replace(**changes) if changes else PRESETS[name]


def preset_for(name: str, suite: Any) -> str:
    """A preset name; a family name (``care``, ``sac``, ``pcgrad``, ...) picks its preset that fits
    ``suite`` (``-toy`` on the toy family, ``-mt10`` up to 10 tasks, ``-mt50`` beyond)."""
    if name in PRESETS:
        return name
    size = "toy" if suite.family == "toy" else "mt10" if suite.n_tasks <= 10 else "mt50"
    if f"{name}-{size}" in PRESETS:
        return f"{name}-{size}"
    get_config(name)  # raises with the closest names
    return name


def config_from_dict(d: dict[str, Any]) -> SACConfig:
    """An agent config saved as a plain dict (a checkpoint's), as its method's dataclass."""
    name = d.get("name")
    if name not in METHODS:
        raise KeyError(f"the saved agent config names method {name!r}; this bcmdp knows {', '.join(METHODS)}")
    return METHODS[name].config.from_dict(d)


def make_agent(
    name_or_config: str | SACConfig,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    device: str | torch.device = "auto",
    seed: int = 0,
    **changes: Any,
) -> SACAgent:
    """An agent from a preset name (``"care-mt10"``) or a config, and a bcmdp env's spaces."""
    config = get_config(name_or_config, **changes) if isinstance(name_or_config, str) else name_or_config
    if changes and not isinstance(name_or_config, str):
        config = config.replace(**changes)
    if config.name not in METHODS:
        raise KeyError(f"no method {config.name!r}; known: {', '.join(METHODS)}")
    method = METHODS[config.name]
    if not isinstance(config, method.config):
        raise TypeError(f"method {method.name!r} takes {method.config.__name__}, not {type(config).__name__}")
    return SACAgent(config, observation_space, action_space, method.build, device=device, seed=seed)
