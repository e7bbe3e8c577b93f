"""Learning agents for bcmdp: multi-task SAC and CARE.

``agents`` sees the environments only through Gymnasium spaces and bcmdp's public API (a test parses
the imports). The pieces:

- :mod:`agents.common`: the stratified multi-task replay buffer, batched network blocks, seeding and
  device helpers;
- :mod:`agents.sac`: multi-task SAC with a per-task temperature (config, pure loss functions, agent);
- :mod:`agents.care`: CARE, the paper's mixture of encoders with attention from the language context;
- :mod:`agents.registry`: named presets and ``make_agent``.

See ``docs/agents.md`` for the architecture, the hyperparameter table and every switch.
"""

from __future__ import annotations

from typing import Any

__all__ = ["PRESETS", "make_agent"]


def __getattr__(name: str) -> Any:
    """``agents.PRESETS`` and ``agents.make_agent``, imported on first use: the registry imports torch,
    which a light submodule (``python -m agents.train --help``) must not wait for."""
    if name in __all__:
        from agents import registry

        return getattr(registry, name)
    raise AttributeError(f"module 'agents' has no attribute {name!r}")
