"""CARE: a mixture of state encoders with attention from the task's language context."""

from agents.care.config import CAREConfig
from agents.care.encoders import CAREEncoder, attention_weights
from agents.care.method import METHOD

__all__ = ["METHOD", "CAREConfig", "CAREEncoder", "attention_weights"]
