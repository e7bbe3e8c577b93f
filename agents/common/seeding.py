"""Seeding without global random state."""

from __future__ import annotations

import numpy as np


def training_rng(seed: int) -> np.random.Generator:
    """The trainer's numpy generator (buffer sampling, random exploration) for ``seed``.

    Derived through ``np.random.SeedSequence(seed)`` (its first spawned child), so it is independent of
    the agent's torch generators, which are seeded from ``seed`` directly. Nothing global is touched.
    """
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(2)[0])
