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
  ``.zip`` (the algorithm is read from the file). An SB3 archive is loaded without unpickling
  anything from it (see :func:`load_sb3_model`) unless ``trust_pickle=True`` asks for SB3's own loader.

Policy loaders make other packages' saved runs evaluable. A package declares one in the
``bcmdp.policy_loaders`` entry-point group (in its ``pyproject.toml``)::

    [project.entry-points."bcmdp.policy_loaders"]
    my_package = "my_package.eval:LOADER"

where ``LOADER`` has ``claims(spec: str) -> bool`` (cheap, and decided by the file's content, not its
name) and ``load(spec: str, context: PolicyContext) -> policy``, and optionally ``defaults(spec) ->
dict``: the evaluation settings the run was trained and evaluated with (see :func:`policy_defaults`),
which ``bcmdp evaluate`` uses when no ``--protocol`` is given. bcmdp's own agents declare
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
import re
import sys
import warnings
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from gymnasium import spaces

from bcmdp._errors import closest, unknown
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
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    """The keywords the evaluation's vector env was made with (``split``, ``goals``, ``max_episode_steps``,
    ``embedding_model``, ``context``, ...), for loaders that check a saved run against the env."""
    trust_pickle: bool = False
    """Whether the user allowed unpickling the file (which can run code from it): ``--trust-pickle``."""
    options: Mapping[str, str] = field(default_factory=dict)
    """Options for the policy loader (``--policy-option KEY=VALUE``), recorded in the result."""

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
        _no_options(context, repr(spec))
        return _instantiate(spec, context, repr(spec))
    spec = str(spec)
    for predicate, loader in _LOADERS:
        if predicate(spec):
            return as_policy(loader(spec, context), spec)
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
    _no_options(context, spec)  # only a loader reads them: never ignore them silently
    if spec in BUILTIN:
        return _instantiate(BUILTIN[spec], context, spec)
    if path.suffix == ".zip" or (path.is_file() and zipfile.is_zipfile(path)):
        if context is None:
            return SB3Policy(load_sb3_model(path, trust_pickle=False))
        return SB3Policy(
            load_sb3_model(
                path, context.observation_space, context.action_space, trust_pickle=context.trust_pickle
            )
        )
    if ":" in spec and not path.exists():
        return _instantiate(_import_attribute(spec), context, spec)
    if path.exists():
        raise PolicyLoadError(
            f"don't know how to load a policy from {spec!r}: pass a Stable-Baselines3 .zip, a "
            "'module:attribute' name, or register a loader with "
            "bcmdp.evaluation.register_policy_loader(predicate, loader)"
        )
    close = closest(spec, BUILTIN) if not any(c in spec for c in "/\\.:") else None
    raise PolicyLoadError(
        f"policy {spec!r} is neither a file nor 'module:attribute'"
        + (f"; did you mean {close!r}? Or" if close else ":")
        + " pass a saved model path, 'package.module:attribute', 'file.py:attribute', or one of "
        + ", ".join(repr(b) for b in BUILTIN)
    )


def _no_options(context: PolicyContext | None, name: str) -> None:
    options = dict(getattr(context, "options", None) or {})
    if options:
        raise PolicyLoadError(
            f"policy options {sorted(options)} were given, but {name} is not loaded by a policy loader that "
            "reads them (options are for saved runs, e.g. the bundled agents' allow_new_embeddings)"
        )


DEFAULT_KEYS = ("protocol", "episodes_per_task", "max_episode_steps", "goals", "seed", "env_kwargs")
"""What a loader's ``defaults(spec)`` may return."""


def policy_defaults(spec: Any) -> tuple[str, dict[str, Any]] | None:
    """``(loader name, settings)`` of a saved run whose loader offers them, else None.

    An entry-point loader may have ``defaults(spec) -> dict`` with any of :data:`DEFAULT_KEYS`: the
    ``protocol`` preset its run was evaluated with during training, ``episodes_per_task``,
    ``max_episode_steps``, ``goals``, ``seed`` (with ``goals="fixed"`` the seed picks the goals) and
    ``env_kwargs``. ``bcmdp evaluate`` applies them when no ``--protocol`` is given, so a run is scored
    by default the way it was scored while training (on its training goals) and the command says so.
    """
    if not isinstance(spec, str | Path) or not Path(spec).exists():
        return None
    spec = str(spec)
    for name, plugin in entry_point_loaders():
        if not plugin.claims(spec):
            continue
        defaults = getattr(plugin, "defaults", None)
        if not callable(defaults):
            return None
        settings = dict(defaults(spec) or {})
        extra = sorted(set(settings) - set(DEFAULT_KEYS))
        if extra:
            raise PolicyLoadError(
                f"the {name!r} policy loader's defaults() returned {extra}; it may return only "
                f"{', '.join(DEFAULT_KEYS)}"
            )
        return name, settings
    return None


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
    "maskable": "sb3_contrib:MaskablePPO",
    "ppo_recurrent": "sb3_contrib:RecurrentPPO",
    "recurrent": "sb3_contrib:RecurrentPPO",
}

SB3_REPLACED = {
    # what the env gives
    "observation_space": "the env's observation space",
    "action_space": "the env's action space",
    # chosen by name from the algorithm's own policies
    "policy_class": "the algorithm's policy of the same name",
    # training state and schedules, not used by predict(): neutral values
    "lr_schedule": "rebuilt from learning_rate",
    "learning_rate": "a constant",
    "clip_range": "a constant",
    "clip_range_vf": "None",
    "exploration_schedule": "rebuilt from the exploration settings",
    "train_freq": "1 step",
    "action_noise": "None",
    "replay_buffer_class": "the default buffer",
    "rollout_buffer_class": "the default buffer",
    "_last_obs": "None",
    "_last_original_obs": "None",
    "_last_episode_starts": "None",
    "_last_lstm_states": "None",
    "ep_info_buffer": "None",
    "ep_success_buffer": "None",
}
"""Every entry of an SB3 archive's ``data`` that SB3 would unpickle and bcmdp replaces instead (with what).
Any other pickled entry (e.g. ``policy_kwargs`` holding classes) is refused unless ``trust_pickle``."""


def _sb3_data(path: str | Path) -> dict[str, Any]:
    """The JSON ``data`` entry of an SB3 archive, parsed (nothing is unpickled)."""
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
    except (OSError, zipfile.BadZipFile, KeyError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise PolicyLoadError(
            f"{path} is not a Stable-Baselines3 model file ({type(err).__name__}: {err}); save one with "
            "model.save(path)"
        ) from err
    if not isinstance(data, dict) or not isinstance(data.get("policy_class"), dict):
        raise PolicyLoadError(
            f"{path} is not a Stable-Baselines3 model file (its 'data' entry names no policy_class); save "
            "one with model.save(path)"
        )
    return data


def _is_pickled(entry: Any) -> bool:
    return isinstance(entry, dict) and ":serialized:" in entry


def sb3_algorithm_of(path: str | Path, data: Mapping[str, Any] | None = None) -> str:
    """``"package:Class"`` of the SB3 algorithm that saved ``path``, read from the plain-text parts of its
    ``data`` entry (the policy's module, and the settings only PPO or TRPO have); nothing is unpickled."""
    data = _sb3_data(path) if data is None else data
    module = str(data["policy_class"].get("__module__", ""))
    # e.g. "stable_baselines3.sac.policies", "sb3_contrib.tqc.policies", "sb3_contrib.common.maskable..."
    parts = module.split(".")
    if module == "stable_baselines3.common.policies":  # A2C, PPO and TRPO share the actor-critic policies
        if "cg_max_steps" in data:
            return _SB3_ALGOS["trpo"]
        return _SB3_ALGOS["ppo"] if "clip_range" in data else _SB3_ALGOS["a2c"]
    if len(parts) >= 3 and parts[0] == "sb3_contrib" and parts[1] == "common" and parts[2] in _SB3_ALGOS:
        return _SB3_ALGOS[parts[2]]
    if len(parts) >= 2 and parts[1] in _SB3_ALGOS:
        return _SB3_ALGOS[parts[1]]
    raise PolicyLoadError(
        f"cannot tell which Stable-Baselines3 algorithm saved {path} (policy module {module!r}); load it "
        "yourself and pass 'your_module:model' instead"
    )


def _sb3_class(path: Path, algorithm: str) -> Any:
    package, _, cls_name = algorithm.partition(":")
    try:
        return getattr(importlib.import_module(package), cls_name)
    except ImportError as err:
        raise PolicyLoadError(
            f"{path} was saved by {package}.{cls_name}, which is not installed: pip install {package}"
        ) from err


def _sb3_policy_class(path: Path, algo: Any, entry: Mapping[str, Any]) -> Any:
    """The algorithm's policy class that the archive names (by the qualified name of its ``__init__``)."""
    match = re.match(r"<function (\w+)\.__init__", str(entry.get("__init__", "")))
    name = match.group(1) if match else None
    for cls in algo.policy_aliases.values():
        if cls.__name__ == name:
            return cls
    raise PolicyLoadError(
        f"{path} uses the policy class {name or entry.get(':type:')!r} from {entry.get('__module__')!r}, "
        f"which is not one of {algo.__name__}'s own policies ({', '.join(algo.policy_aliases)}); a custom "
        "class can only be restored by unpickling it, which runs code from the file. If you trust the "
        "file, pass --trust-pickle (trust_pickle=True)"
    )


_SHAPE = re.compile(r"\((\d+(?:, ?\d+)*),?\)")


def _stored_spaces(entry: Any) -> dict[str, str]:
    """``{key: repr}`` of the sub-spaces of a pickled Dict space, read from its plain-text ``spaces``."""
    text = entry.get("spaces", "") if isinstance(entry, dict) else ""
    keys = re.findall(r"'([^']+)': ", str(text))
    parts = re.split(r"'[^']+': ", str(text))[1:]
    return {k: v.strip().rstrip(",}").strip() for k, v in zip(keys, parts)}


def _size(space_repr: str) -> str | None:
    """The shape (Box) or size (Discrete) a space's repr shows, as text to compare."""
    if space_repr.startswith("Discrete("):
        return space_repr.split("(", 1)[1].split(")")[0].split(",")[0].strip()
    shape = _SHAPE.search(space_repr)
    return shape.group(1).replace(" ", "") if shape else None


def _space_size(space: spaces.Space) -> str | None:
    if isinstance(space, spaces.Discrete):
        return str(int(space.n))
    return ",".join(str(d) for d in space.shape) if space.shape is not None else None


def _brief(space: spaces.Space | None) -> str:
    """A one-line description of a space (a Box's bounds can fill a screen)."""
    if space is None or isinstance(space, spaces.Discrete):
        return repr(space)
    return f"{type(space).__name__} of shape {space.shape}"


def _sb3_spaces(
    path: Path, data: Mapping[str, Any], observation_space: spaces.Space, action_space: spaces.Space
) -> tuple[spaces.Space, spaces.Space]:
    """The env's spaces, restricted to the observation keys the model was trained on; a key the env
    lacks or a size that differs is an error before anything is loaded."""
    stored = _stored_spaces(data.get("observation_space"))
    if stored and isinstance(observation_space, spaces.Dict):
        missing = [k for k in stored if k not in observation_space.spaces]
        if missing:
            context = json.dumps({"context": [k for k in stored if k != "observation"]})
            raise PolicyLoadError(
                f"{path} was trained on observations with keys {sorted(stored)}, but the env gives "
                f"{sorted(observation_space.spaces)} (missing {missing}): build the env with the same "
                f"context, e.g. --env-kwargs '{context}'"
            )
        observation_space = spaces.Dict({k: observation_space.spaces[k] for k in stored})
        for key, text in stored.items():
            want, got = _size(text), _space_size(observation_space.spaces[key])
            if want is not None and got is not None and want != got:
                raise PolicyLoadError(
                    f"{path} was trained on obs[{key!r}] of size {want} ({text.split(',')[0]}...), but this "
                    f"env gives {_brief(observation_space.spaces[key])}: the model's input size does not fit "
                    "this env; evaluate it on the env (and context, embedding model) it was trained on"
                )
    stored_action = data.get("action_space")
    shape = stored_action.get("_shape") if isinstance(stored_action, dict) else None
    if isinstance(shape, list) and tuple(shape) != tuple(getattr(action_space, "shape", ()) or ()):
        raise PolicyLoadError(
            f"{path} acts in a space of shape {tuple(shape)}, but this env's actions have shape "
            f"{action_space.shape}: evaluate it on the env it was trained on"
        )
    return observation_space, action_space


def _schedule_value(entry: Any) -> float:
    """The constant a pickled SB3 schedule shows in its plain text (``ConstantSchedule(val=0.2)``), or 0."""
    match = re.search(r"val=([-+0-9.eE]+)", json.dumps(entry))
    return float(match.group(1)) if match else 0.0


def _sb3_replacements(
    path: Path,
    algo: Any,
    data: Mapping[str, Any],
    observation_space: spaces.Space,
    action_space: spaces.Space,
) -> dict[str, Any]:
    """``custom_objects`` for SB3's loader that cover every pickled entry of ``data`` (so SB3 unpickles
    none of them); an entry not in :data:`SB3_REPLACED` is refused."""
    refused = sorted(k for k, v in data.items() if _is_pickled(v) and k not in SB3_REPLACED)
    if refused:
        kinds = ", ".join(f"{k} ({data[k].get(':type:', '?')})" for k in refused)
        raise PolicyLoadError(
            f"{path} holds pickled objects bcmdp will not unpickle ({kinds}): unpickling runs code from the "
            "file. bcmdp loads SB3 archives from their weights and the env's spaces only; a model saved with "
            "custom classes (e.g. in policy_kwargs) needs SB3's own loader: pass --trust-pickle "
            "(trust_pickle=True) if you trust the file and whoever made it"
        )
    obs_space, act_space = _sb3_spaces(path, data, observation_space, action_space)
    replaced: dict[str, Any] = {
        "observation_space": obs_space,
        "action_space": act_space,
        "policy_class": _sb3_policy_class(path, algo, data["policy_class"]),
        "buffer_size": 1,  # prediction needs no replay buffer
    }
    for key in SB3_REPLACED:
        if key in replaced or not _is_pickled(data.get(key)):
            continue
        if key in ("learning_rate", "clip_range"):
            replaced[key] = _schedule_value(data[key])
        elif key == "train_freq":
            replaced[key] = 1
        else:
            replaced[key] = None
    return replaced


def load_sb3_model(
    path: str | Path,
    observation_space: spaces.Space | None = None,
    action_space: spaces.Space | None = None,
    *,
    trust_pickle: bool = False,
) -> Any:
    """Load a Stable-Baselines3 ``.zip`` on the CPU, for prediction, with the algorithm that saved it.

    By default nothing in the file is unpickled, so loading it cannot run code: the spaces are the env's
    (``observation_space``, ``action_space``: required), the policy class is the algorithm's own of the
    name the file records, the weights are read with ``torch.load(weights_only=True)``, and every other
    pickled entry is replaced by a neutral value (:data:`SB3_REPLACED`) or refused. A model whose input
    sizes do not fit the spaces is refused before loading. ``trust_pickle=True`` uses SB3's own loader,
    which unpickles the file's objects: only for files you trust.
    """
    path = Path(path)
    if not path.is_file():
        raise PolicyLoadError(f"policy file {str(path)!r} does not exist; check the path")
    data = _sb3_data(path)
    algo = _sb3_class(path, sb3_algorithm_of(path, data))
    if trust_pickle:
        model = algo.load(str(path), device="cpu", custom_objects={"buffer_size": 1})
        if observation_space is not None and action_space is not None:
            _check_sb3_fits(path, model, observation_space, action_space)
        return model
    if observation_space is None or action_space is None:
        raise PolicyLoadError(
            f"loading {path} without unpickling needs the env's observation_space and action_space; pass "
            "them, or trust_pickle=True if you trust the file"
        )
    custom = _sb3_replacements(path, algo, data, observation_space, action_space)
    try:
        return algo.load(str(path), device="cpu", custom_objects=custom)
    except Exception as err:  # e.g. weights of other sizes, or a weights file that is not weights only
        first = str(err).strip().splitlines()[0][:300] if str(err).strip() else type(err).__name__
        raise PolicyLoadError(
            f"{path}: its weights could not be loaded for this env's observation and action spaces "
            f"({type(err).__name__}: {first}); evaluate it on the env (and context, embedding model) it was "
            "trained on"
        ) from err


def _check_sb3_fits(
    path: Path, model: Any, observation_space: spaces.Space, action_space: spaces.Space
) -> None:
    """A model loaded with its own spaces must take this env's inputs (same keys and sizes)."""
    theirs = model.observation_space
    if isinstance(theirs, spaces.Dict) and isinstance(observation_space, spaces.Dict):
        for key, space in theirs.spaces.items():
            mine = observation_space.spaces.get(key)
            if mine is None or _space_size(mine) != _space_size(space):
                raise PolicyLoadError(
                    f"{path} was trained on obs[{key!r}] = {_brief(space)}, but this env gives "
                    f"{_brief(mine)}: the model's input size does not fit this env"
                )
    if tuple(model.action_space.shape or ()) != tuple(action_space.shape or ()):
        raise PolicyLoadError(
            f"{path} acts in a space of shape {model.action_space.shape}, this env in {action_space.shape}"
        )
