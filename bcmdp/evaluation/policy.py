"""The ``Policy`` protocol and the adapters that turn agents into one.

A policy maps a *batched* observation dict (one row per sub-env of the evaluation's vector env) to a
batch of actions, and may have a ``reset(mask)`` method that :func:`bcmdp.evaluation.evaluate` calls
with a boolean array whenever the sub-envs of ``mask`` start a new episode. Nothing else is required:
a plain function ``obs -> actions`` is a policy.

:func:`load_policy` turns a command-line name into a policy:

- ``random`` or ``zeros``: the two built-in baselines (uniform actions from a seeded generator, or 0);
- ``oracle``: the scripted policy of the env family (:func:`bcmdp.envs.toy.oracle_action` or
  Meta-World's hand-written policies through :func:`bcmdp.envs.metaworld.scripted_action`);
- ``module:attribute`` or ``path/to/file.py:attribute``: an object. A class, or a function whose
  parameters are all named from ``observation_space``, ``action_space``, ``env_id``, ``tasks``, ``seed``
  (and have no other required one), is a *factory*: it is called with those it names and must return a
  policy. Any other callable (e.g. ``def act(obs): ...``) is the policy itself;
- a path to a saved model: anything a policy loader claims (see below), or a Stable-Baselines3
  ``.zip`` (the algorithm is read from the file).

Policy loaders make other packages' saved runs evaluable. A package declares one in the
``bcmdp.policy_loaders`` entry-point group (in its ``pyproject.toml``)::

    [project.entry-points."bcmdp.policy_loaders"]
    my_package = "my_package.eval:LOADER"

where ``LOADER`` has ``claims(spec: str) -> bool`` (cheap, and decided by the file's content, not its
name) and ``load(spec: str, context: PolicyContext) -> policy``; bcmdp's own agents declare
``agents.policy:RUN_LOADER`` this way. :func:`register_policy_loader` does the same at run time.
bcmdp imports no agent package by name.

Nothing here imports torch or Stable-Baselines3 until an SB3 model is actually loaded.
"""

from __future__ import annotations

import functools
import importlib
import importlib.metadata
import importlib.util
import inspect
import json
import sys
import warnings
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from gymnasium import spaces

from bcmdp._errors import unknown
from bcmdp.envs.toy import oracle_action
from bcmdp.registration import suite_of

Observation = Mapping[str, Any]
"""A batched observation: ``{"observation": (N, D), "task_id": (N,), "embedding": (N, E), ...}``."""


class PolicyLoadError(ValueError):
    """A policy name that cannot be turned into a policy; the message says what to do instead."""


@runtime_checkable
class Policy(Protocol):
    """A callable from a batched observation dict to an ``(N, *action_shape)`` array of actions.

    Implement ``reset(mask)`` as well if the policy keeps state across steps (a recurrent policy, a
    history buffer); it is optional, and :func:`as_policy` supplies a no-op.
    """

    def __call__(self, obs: Observation) -> np.ndarray: ...


@dataclass(frozen=True)
class PolicyContext:
    """What a policy factory may ask for by parameter name."""

    observation_space: spaces.Space
    """The single (unbatched) observation space of one sub-env."""
    action_space: spaces.Space
    """The single (unbatched) action space."""
    env_id: str
    tasks: tuple[str, ...]
    """The task of each sub-env, in order (one row of the batch each)."""
    seed: int

    def kwargs_for(self, fn: Callable) -> dict[str, Any]:
        names = _parameter_names(fn)
        return {k: getattr(self, k) for k in FACTORY_PARAMETERS if k in names}


FACTORY_PARAMETERS = ("observation_space", "action_space", "env_id", "tasks", "seed")


class FunctionPolicy:
    """A plain function ``obs -> actions`` as a :class:`Policy` (``reset`` does nothing)."""

    def __init__(self, fn: Callable[[Observation], Any], name: str | None = None) -> None:
        self.fn = fn
        self.name = name or getattr(fn, "__qualname__", repr(fn))

    def __call__(self, obs: Observation) -> np.ndarray:
        return np.asarray(self.fn(obs))

    def reset(self, mask: np.ndarray) -> None:
        pass

    def __repr__(self) -> str:
        return f"FunctionPolicy({self.name})"


class RandomPolicy:
    """Uniform random actions from a ``Box`` action space, from a generator seeded by the evaluation."""

    def __init__(self, action_space: spaces.Box, seed: int = 0) -> None:
        if not isinstance(action_space, spaces.Box):
            raise PolicyLoadError(f"the random policy needs a Box action space, got {action_space}")
        self.low = np.broadcast_to(action_space.low, action_space.shape).astype(np.float64)
        self.high = np.broadcast_to(action_space.high, action_space.shape).astype(np.float64)
        self.rng = np.random.default_rng([seed, 0xE7A1])

    def __call__(self, obs: Observation) -> np.ndarray:
        n = len(obs["observation"])
        return self.rng.uniform(self.low, self.high, size=(n, *self.low.shape)).astype(np.float32)

    def reset(self, mask: np.ndarray) -> None:
        pass


class ZeroPolicy:
    """All-zero actions (a trivial policy for timing the environment)."""

    def __init__(self, action_space: spaces.Box) -> None:
        self.shape = action_space.shape

    def __call__(self, obs: Observation) -> np.ndarray:
        return np.zeros((len(obs["observation"]), *self.shape), dtype=np.float32)

    def reset(self, mask: np.ndarray) -> None:
        pass


class OraclePolicy:
    """The env family's scripted policy: the toy oracle, or Meta-World's hand-written policies."""

    def __init__(self, env_id: str, tasks: Sequence[str]) -> None:
        self.tasks = tuple(tasks)
        suite = suite_of(env_id, task=self.tasks[0] if len(set(self.tasks)) == 1 else None)
        self.suite = suite.name
        self.toy = suite.family == "toy"

    def __call__(self, obs: Observation) -> np.ndarray:
        if self.toy:
            return oracle_action(obs, suite=self.suite)
        from bcmdp.envs.metaworld import scripted_action  # imports metaworld, so only here

        return np.stack([scripted_action(t, s) for t, s in zip(self.tasks, obs["observation"])])

    def reset(self, mask: np.ndarray) -> None:
        pass


class SB3Policy:
    """A Stable-Baselines3 model as a :class:`Policy`: ``model.predict(obs, deterministic=True)``.

    The recurrent state (``sb3_contrib``'s recurrent models) is carried between steps and cleared at
    episode starts; for other models ``state`` is simply ``None``.
    """

    def __init__(self, model: Any, deterministic: bool = True) -> None:
        self.model = model
        self.deterministic = deterministic
        self._state: Any = None
        self._starts: np.ndarray | None = None

    def __call__(self, obs: Observation) -> np.ndarray:
        n = len(obs["observation"])
        if self._starts is None or len(self._starts) != n:
            self._starts = np.ones(n, dtype=bool)
        obs = {k: v for k, v in obs.items() if k in getattr(self.model.observation_space, "spaces", obs)}
        actions, self._state = self.model.predict(
            obs, state=self._state, episode_start=self._starts, deterministic=self.deterministic
        )
        self._starts = np.zeros(n, dtype=bool)
        return np.asarray(actions)

    def reset(self, mask: np.ndarray) -> None:
        mask = np.asarray(mask, dtype=bool)
        if self._starts is None or len(self._starts) != len(mask):
            self._starts = mask.copy()
        else:
            self._starts = self._starts | mask

    def __repr__(self) -> str:
        return f"SB3Policy({type(self.model).__name__})"


def as_policy(obj: Any, name: str | None = None) -> Any:
    """``obj`` as something with ``__call__`` and ``reset``: SB3 models and plain functions are wrapped."""
    if hasattr(obj, "predict") and not callable(obj):  # a Stable-Baselines3 model (or one like it)
        return SB3Policy(obj)
    if not callable(obj):
        raise PolicyLoadError(
            f"{name or obj!r} is not a policy: expected a callable obs -> actions, an object with "
            "__call__ (and optionally reset(mask)), or a Stable-Baselines3 model"
        )
    if callable(getattr(obj, "reset", None)):
        return obj
    return FunctionPolicy(obj, name)


# -- loading from a name ------------------------------------------------------------------------------

LOADER_GROUP = "bcmdp.policy_loaders"
"""The entry-point group through which packages make their saved policies loadable."""

Loader = Callable[[str, PolicyContext], Any]
_LOADERS: list[tuple[Callable[[str], bool], Loader]] = []


class PolicyLoader(Protocol):
    """What an entry point of the ``bcmdp.policy_loaders`` group names."""

    def claims(self, spec: str) -> bool:
        """Whether this loader handles ``spec`` (a path or name), decided by content and cheaply."""
        ...

    def load(self, spec: str, context: PolicyContext) -> Any:
        """The policy (a callable, an object with ``__call__`` and ``reset``, or an SB3 model)."""
        ...


@functools.cache
def entry_point_loaders() -> tuple[tuple[str, PolicyLoader], ...]:
    """``(name, loader)`` of every installed ``bcmdp.policy_loaders`` entry point. One that cannot be
    imported is skipped with a warning naming it (a broken plugin must not break evaluation)."""
    found = []
    for ep in importlib.metadata.entry_points(group=LOADER_GROUP):
        try:
            loader = ep.load()
        except Exception as err:  # a plugin's own import error
            warnings.warn(f"policy loader {ep.name!r} ({ep.value}) failed to import: {err}", stacklevel=2)
            continue
        if not (callable(getattr(loader, "claims", None)) and callable(getattr(loader, "load", None))):
            warnings.warn(
                f"policy loader {ep.name!r} ({ep.value}) has no claims(spec) and load(spec, context)",
                stacklevel=2,
            )
            continue
        found.append((ep.name, loader))
    return tuple(found)


def register_policy_loader(predicate: Callable[[str], bool], loader: Loader) -> None:
    """Teach :func:`load_policy` a new kind of saved policy at run time (tried before the entry-point
    loaders and the built-in ones, newest first).

    ``predicate(spec)`` says whether ``loader`` handles the name ``spec``; ``loader(spec, context)``
    returns a policy (or an SB3 model, or a function). ``context`` is a :class:`PolicyContext`.

    >>> register_policy_loader(lambda s: s.endswith(".ckpt"), lambda s, ctx: my_load(s))  # doctest: +SKIP
    """
    _LOADERS.insert(0, (predicate, loader))


def unregister_policy_loader(loader: Loader) -> None:
    """Forget a loader given to :func:`register_policy_loader`."""
    _LOADERS[:] = [(p, lo) for p, lo in _LOADERS if lo is not loader]


BUILTIN = {"random": RandomPolicy, "zeros": ZeroPolicy, "oracle": OraclePolicy}


def load_policy(spec: str | Any, context: PolicyContext) -> Any:
    """A policy (with ``reset``) from a command-line name or an object; see the module docstring."""
    if not isinstance(spec, str | Path):
        return _instantiate(spec, context, repr(spec))
    spec = str(spec)
    for predicate, loader in _LOADERS:
        if predicate(spec):
            return as_policy(loader(spec, context), spec)
    if spec in BUILTIN:
        return _instantiate(BUILTIN[spec], context, spec)
    path = Path(spec)
    if path.exists():
        for name, plugin in entry_point_loaders():
            if plugin.claims(spec):
                try:
                    loaded = plugin.load(spec, context)
                except Exception as err:  # any failure of a plugin is a load failure of this name
                    first = str(err).splitlines()[0] if str(err) else type(err).__name__
                    raise PolicyLoadError(f"the {name!r} policy loader failed on {spec}: {first}") from err
                return as_policy(loaded, spec)
    if path.suffix == ".zip" or (path.is_file() and zipfile.is_zipfile(path)):
        return SB3Policy(load_sb3_model(path))
    if ":" in spec and not path.exists():
        return _instantiate(_import_attribute(spec), context, spec)
    if path.exists():
        raise PolicyLoadError(
            f"don't know how to load a policy from {spec!r}: pass a Stable-Baselines3 .zip, a "
            "'module:attribute' name, or register a loader with "
            "bcmdp.evaluation.register_policy_loader(predicate, loader)"
        )
    raise PolicyLoadError(
        f"policy {spec!r} is neither a file nor 'module:attribute': pass a saved model path, "
        "'package.module:attribute', 'file.py:attribute', or one of " + ", ".join(repr(b) for b in BUILTIN)
    )


def _parameter_names(fn: Callable) -> set[str]:
    try:
        return set(inspect.signature(fn).parameters)
    except (TypeError, ValueError):
        return set()


def _is_factory(obj: Any) -> bool:
    """A class, or a function whose required parameters all come from :data:`FACTORY_PARAMETERS`."""
    if inspect.isclass(obj):
        return True
    if not (inspect.isfunction(obj) or inspect.ismethod(obj)):
        return False
    params = inspect.signature(obj).parameters.values()
    positional = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    required = [p for p in params if p.default is inspect.Parameter.empty and p.kind in positional]
    return all(p.name in FACTORY_PARAMETERS for p in required)


def _instantiate(obj: Any, context: PolicyContext, name: str) -> Any:
    if _is_factory(obj):
        try:
            obj = obj(**context.kwargs_for(obj))
        except TypeError as err:
            raise PolicyLoadError(
                f"calling the policy factory {name} failed ({err}); a factory may take only "
                f"{', '.join(FACTORY_PARAMETERS)} (by name)"
            ) from err
    return as_policy(obj, name)


def _import_attribute(spec: str) -> Any:
    module_name, _, attr = spec.rpartition(":")
    if not module_name or not attr:
        raise PolicyLoadError(f"policy {spec!r} must look like 'package.module:attribute'")
    try:
        if module_name.endswith(".py"):
            file = Path(module_name)
            if not file.is_file():
                raise PolicyLoadError(f"policy file {module_name!r} does not exist; check the path")
            mod_name = f"_bcmdp_policy_{abs(hash(file.resolve()))}"
            module_spec = importlib.util.spec_from_file_location(mod_name, file)
            if module_spec is None or module_spec.loader is None:
                raise PolicyLoadError(f"cannot import {module_name!r} as a Python file; check the path")
            module = importlib.util.module_from_spec(module_spec)
            sys.modules[mod_name] = module
            module_spec.loader.exec_module(module)
        else:
            module = importlib.import_module(module_name)
    except PolicyLoadError:
        raise
    except Exception as err:  # an import error inside the user's module is still a load failure
        raise PolicyLoadError(
            f"cannot import {module_name!r} for policy {spec!r} ({type(err).__name__}: {err}); "
            "check the module name and that its folder is on PYTHONPATH"
        ) from err
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            public = [n for n in dir(module) if not n.startswith("_")]
            raise PolicyLoadError(str(unknown(f"attribute of {module_name}", attr, public))) from None
        obj = getattr(obj, part)
    return obj


_SB3_ALGOS = {
    "a2c": "stable_baselines3:A2C",
    "ddpg": "stable_baselines3:DDPG",
    "dqn": "stable_baselines3:DQN",
    "ppo": "stable_baselines3:PPO",
    "sac": "stable_baselines3:SAC",
    "td3": "stable_baselines3:TD3",
    "ars": "sb3_contrib:ARS",
    "crossq": "sb3_contrib:CrossQ",
    "qrdqn": "sb3_contrib:QRDQN",
    "tqc": "sb3_contrib:TQC",
    "trpo": "sb3_contrib:TRPO",
    "ppo_mask": "sb3_contrib:MaskablePPO",
    "ppo_recurrent": "sb3_contrib:RecurrentPPO",
}


def sb3_algorithm_of(path: str | Path) -> str:
    """``"package:Class"`` of the SB3 algorithm that saved ``path`` (read from its ``policy_class``)."""
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
    except (OSError, zipfile.BadZipFile, KeyError, json.JSONDecodeError) as err:
        raise PolicyLoadError(
            f"{path} is not a Stable-Baselines3 model file ({type(err).__name__}: {err}); save one with "
            "model.save(path)"
        ) from err
    module = str(data.get("policy_class", {}).get("__module__", ""))
    # e.g. "stable_baselines3.sac.policies" or "sb3_contrib.tqc.policies"
    parts = module.split(".")
    if len(parts) >= 2 and parts[1] in _SB3_ALGOS:
        return _SB3_ALGOS[parts[1]]
    raise PolicyLoadError(
        f"cannot tell which Stable-Baselines3 algorithm saved {path} (policy module {module!r}); load it "
        "yourself and pass 'your_module:model' instead"
    )


def load_sb3_model(path: str | Path) -> Any:
    """Load a Stable-Baselines3 ``.zip`` on the CPU with the algorithm that saved it."""
    path = Path(path)
    if not path.is_file():
        raise PolicyLoadError(f"policy file {str(path)!r} does not exist; check the path")
    package, _, cls_name = sb3_algorithm_of(path).partition(":")
    try:
        cls = getattr(importlib.import_module(package), cls_name)
    except ImportError as err:
        raise PolicyLoadError(
            f"{path} was saved by {package}.{cls_name}, which is not installed: pip install {package}"
        ) from err
    return cls.load(str(path), device="cpu")
