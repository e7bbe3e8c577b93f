"""CARE: mixture of state encoders with attention from the task's language context."""

from agents.care.agent import CAREAgent
from agents.care.config import CAREConfig
from agents.care.encoders import CAREEncoder, attention_weights

__all__ = ["CAREAgent", "CAREConfig", "CAREEncoder", "attention_weights"]
