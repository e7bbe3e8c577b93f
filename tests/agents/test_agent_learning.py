"""Learning smoke tests on the toy suite: the trained deterministic policy must clearly beat uniform
random actions on the same episodes (random: return about -49, success about 0.06)."""

from __future__ import annotations

import numpy as np
import pytest

from agents.common.quicktrain import evaluate, train

TOY = "bcmdp/Toy-v0"


def random_policy(seed: int):
    rng = np.random.default_rng(seed)
    return lambda obs: rng.uniform(-1, 1, (obs["observation"].shape[0], 2)).astype(np.float32)


def test_care_learns_on_the_toy_suite() -> None:
    """1,200 vector steps (about 14,000 transitions, 1,100 updates) of care-toy, about 30 s.
    Measured (retuned preset, seed 0): return -30.1 against random -48.9."""
    agent = train("care-toy", TOY, steps=1200, seed=0)
    trained = evaluate(agent, TOY, episodes=4, seed=100)
    rand = evaluate(random_policy(0), TOY, episodes=4, seed=100)
    assert trained["return"] > rand["return"] + 10.0, (trained, rand)


@pytest.mark.slow
@pytest.mark.parametrize("bf16", [False, True])
def test_care_learns_in_fp32_and_bf16(bf16: bool) -> None:
    """6,000 vector steps, in fp32 and under bf16 autocast (the learning effect of bf16, checked).
    Measured (seed 1): return -25.4 (fp32) and -25.2 (bf16) against random about -47."""
    agent = train("care-toy", TOY, steps=6000, seed=1, bf16=bf16)
    trained = evaluate(agent, TOY, episodes=10, seed=200)
    rand = evaluate(random_policy(1), TOY, episodes=10, seed=200)
    assert trained["return"] > rand["return"] + 15.0, (trained, rand)
