"""The SAC core (per-task learned temperature) and multi-task SAC as a method on it."""

from agents.sac.agent import SACAgent
from agents.sac.config import SACConfig
from agents.sac.method import METHOD
from agents.sac.parts import Encoder, GradientRule, Loss, MeanGradient, Method, Parts

__all__ = [
    "METHOD",
    "Encoder",
    "GradientRule",
    "Loss",
    "MeanGradient",
    "Method",
    "Parts",
    "SACAgent",
    "SACConfig",
]
