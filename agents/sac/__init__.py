"""Multi-task SAC with a per-task learned temperature."""

from agents.sac.agent import SACAgent
from agents.sac.config import SACConfig

__all__ = ["SACAgent", "SACConfig"]
