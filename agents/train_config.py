"""What a training run is: :class:`TrainConfig`, the trainer's own settings (the agent's live in its
config). A module of its own, without torch, so that ``python -m agents.train --help`` is quick: the
command line's flags and help text are this dataclass's fields and docstrings."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import tyro

from agents.common.config import Config
from agents.envs import episode_steps, experiment_env_kwargs
from bcmdp.experiments import DEFAULT_EXPERIMENT, env_kwargs_for, get_experiment
from bcmdp.experiments import ENV_KEYWORDS as EXPERIMENT_ENV_KEYWORDS
from bcmdp.suites import Suite


@dataclass(frozen=True)
class TrainConfig(Config):
    """What to train on, for how long, and what to record. The agent's own hyperparameters live in its
    config (``--agent`` picks a preset, ``--set FIELD=VALUE`` changes fields of it)."""

    env_id: str = "bcmdp/MT10-v0"
    """A bcmdp id; training uses one sub-env per task of ``split``."""
    split: str | None = None
    """The training split; None: the id's default (``train`` for zero-shot ids, whose ``test`` tasks are
    then evaluated as held out)."""
    task: str | None = None
    """The task of ``bcmdp/MT1-v0`` (required there, refused elsewhere)."""
    agent: str = "care"
    """An agent preset (see ``agents.registry.PRESETS``), or ``care`` / ``sac`` for the paper's preset
    that fits the suite (``care-mt10`` up to 10 tasks, ``care-mt50`` beyond, ``care-toy`` on the toy)."""
    steps_per_task: int = 2_000_000
    """Env steps per task (paper: 2M). Rounded up to whole episodes."""
    seed: int = 0
    """Seeds the networks, the policy noise, buffer sampling, exploration, the envs and the fixed goals."""
    experiment: str = DEFAULT_EXPERIMENT
    """The named experiment (``bcmdp.experiments``) that fills every env and evaluation setting below left
    at None: ``bcmdp`` (this project's defaults: v2 rewards, bcmdp's text and MiniLM) or ``paper`` (the CARE
    paper's as far as Meta-World v3 allows: v1 rewards normalised as the released code does, the authors'
    text and RoBERTa vectors). Fields set explicitly win and are listed as deviations in the run."""
    reward_version: str | None = None
    """Meta-World's reward functions, ``v2`` or ``v1``; None: the experiment's (not used on toy ids)."""
    normalize_reward: bool | None = None
    """Scale each task's rewards by their running standard deviation as the released CARE code does (in
    training and evaluation envs; success and recorded returns use raw rewards); None: the experiment's."""
    descriptions: str | None = None
    """The task text: ``bcmdp`` (this project's) or ``mtrl`` (the CARE authors'); None: the experiment's."""
    embedding_model: str | None = None
    """The language model of the context: ``all-MiniLM-L6-v2`` (shipped), ``mtrl-roberta`` (the authors'
    vectors, with ``mtrl`` text), a model folder or a Hugging Face id; None: the experiment's."""
    embedding_transform: str | None = None
    """``none`` or ``center`` (subtract the training tasks' mean embedding); None: the experiment's."""
    max_episode_steps: int | None = None
    """Episode length; None: the experiment's (150, the paper's horizon) on Meta-World ids and the
    registered 50 on toy ids."""
    goals: str | None = None
    """``fixed``: one goal variation per task per seed, the same one the ``care`` evaluation protocol
    uses with that seed (the paper's setting); ``resample``: a fresh variation every episode; None: the
    experiment's (fixed)."""
    eval_every: int | None = None
    """Evaluate every this many env steps per task, at the first episode boundary at or after each
    multiple (step 0 included), and always at the end; 0: only at the end; None: the experiment's
    (both: 10,000; paper: 10,000)."""
    eval_episodes: int | None = None
    """Evaluation episodes per task; None: the experiment's (both: 5; paper: 5)."""
    eval_protocol: str | None = None
    """The ``bcmdp.evaluation`` protocol preset of the periodic evaluations; None: the experiment's
    (``care``)."""
    checkpoint_every: int = 50_000
    """Write ``checkpoint.pt`` every this many env steps per task (at an episode boundary) and at exit."""
    run_dir: str | None = None
    """The run folder; None: ``runs/<env>-<agent>-s<seed>-<time>`` under the current folder."""
    device: str = "auto"
    """``auto`` (CUDA when present, else CPU), ``cpu``, ``cuda:0``, ..."""
    vector_strategy: str = "sync"
    """Training vector env for Meta-World ids: ``sync`` (this process) or ``async`` (a process per task)."""
    eval_vector_strategy: str | None = None
    """Evaluation vector env; None: ``bcmdp.evaluation``'s choice (async for Meta-World on several
    cores)."""
    interpret: bool = True
    """Write the attention and similarity figures at the end (CARE agents)."""
    tensorboard: bool = True
    """Also log to TensorBoard (``run_dir/tb``) when tensorboard is installed."""
    wandb: Literal["off", "offline", "online"] = "off"
    """Also log to Weights & Biases (``run_dir/wandb``, the ``wandb`` extra): ``offline`` writes a local
    run (no network or account; ``wandb sync`` uploads it later), ``online`` streams it (needs ``wandb
    login``)."""
    wandb_project: str = "bcmdp"
    """The W&B project of the run (with ``--wandb``)."""
    video_every: int = 0
    """Record videos at the first evaluation at or after each multiple of this many env steps per task
    (step 0 included) into ``run_dir/videos/step-<step>/<split>/`` (the ``video`` extra); 0: never."""
    video_episodes: int = 1
    """Episodes recorded per task when videos are recorded (one MP4 each)."""
    progress: bool = True
    """Show a tqdm progress bar (env steps/s, updates/s, the latest successes, the evaluation under way)."""
    agent_overrides: Annotated[
        tuple[str, ...], tyro.conf.arg(name="set", metavar="FIELD=VALUE"), tyro.conf.UseAppendAction
    ] = ()
    """``FIELD=VALUE`` changes to the agent preset, typed by the field (repeatable: ``--set
    batch_per_task=64 --set n_experts=4``)."""

    def resolved(self, suite: Suite) -> TrainConfig:
        """This config with every setting left at None filled from its experiment (for ``suite``'s env
        family), so that a run records concrete values."""
        exp = get_experiment(self.experiment)
        fill: dict[str, Any] = {}
        for key, value in env_kwargs_for(exp, suite.family).items():
            if getattr(self, key) is None:
                fill[key] = value
        for key in ("goals", "eval_every", "eval_episodes", "eval_protocol"):
            if getattr(self, key) is None:
                fill[key] = getattr(exp, key)
        if self.max_episode_steps is None:
            fill["max_episode_steps"] = episode_steps(suite, self.env_id, None, exp.max_episode_steps)
        return dataclasses.replace(self, **fill)

    def env_kwargs(self) -> dict[str, Any]:
        """The experiment's env keywords of a resolved config (what every env of the run is built with)."""
        return experiment_env_kwargs(self.to_dict())

    def deviations(self) -> dict[str, tuple[Any, Any]]:
        """``{field: (experiment's value, this run's)}`` for the settings of a resolved config that differ
        from its experiment's (an env setting left None after resolving is one its env family does not
        take, e.g. ``reward_version`` on the toy: not a deviation)."""
        exp = get_experiment(self.experiment)
        out = {}
        for key in EXPERIMENT_ENV_KEYWORDS:
            value = getattr(self, key)
            if key in exp.env_kwargs and value is not None and value != exp.env_kwargs[key]:
                out[key] = (exp.env_kwargs[key], value)
        for key in ("goals", "eval_every", "eval_episodes", "eval_protocol"):
            if getattr(self, key) != getattr(exp, key):
                out[key] = (getattr(exp, key), getattr(self, key))
        return out
