"""Networks of the task's context alone run once per task on a replay batch (agents.sac.parts.per_task):
the rows read out of the per-task result are exactly the per-row ones, the fall-back paths are taken
where they must be, and an update learns the same as with the context encoded row by row."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents import make_agent
from agents.common import ReplayBuffer
from agents.sac.parts import per_task

from .conftest import EMB, TASKS, assert_same_metrics, assert_same_weights

SMALL = {"hidden_dim": 32, "hidden_layers": 2, "batch_per_task": 8}


def sampled(small_spaces, fill, stratified=True, seed=1):
    buf = ReplayBuffer(*small_spaces, capacity=400)
    fill(buf, np.random.default_rng(0), 12)
    return buf.sample(np.random.default_rng(seed), 8, stratified)


def counting(fn):
    """``fn`` that records how many rows each call saw."""
    seen: list[int] = []

    def wrapped(x):
        seen.append(x.shape[0])
        return fn(x)

    return wrapped, seen


@pytest.mark.parametrize("stratified", [True, False])
def test_rows_read_out_of_the_per_task_result_are_exactly_the_per_row_ones(small_spaces, fill, stratified):
    batch = sampled(small_spaces, fill, stratified)
    obs = batch.obs
    assert obs["embedding_table"].shape == (TASKS, EMB)
    assert torch.equal(obs["embedding_table"][obs["task_id"]], obs["embedding"])
    layer = torch.nn.Linear(EMB, 5)
    fn, seen = counting(lambda e: torch.tanh(layer(e)) * 3.7)
    out = per_task(fn, obs, "embedding", TASKS)
    assert seen == [TASKS]  # once per task, not once per row
    assert torch.equal(out, fn(obs["embedding"]))
    ids_fn, ids_seen = counting(lambda ids: torch.sin(ids.float() * 1.3)[:, None] + ids[:, None])
    out = per_task(ids_fn, obs, "task_id", TASKS)
    assert ids_seen == [TASKS]
    assert torch.equal(out, ids_fn(obs["task_id"]))


def test_the_direct_path_where_the_batch_does_not_say_which_rows_share_a_task(small_spaces, fill):
    obs = dict(sampled(small_spaces, fill).obs)
    fn, seen = counting(lambda e: e * 2.0)
    rows = len(obs["task_id"])
    per_task(fn, {k: v for k, v in obs.items() if k != "embedding_table"}, "embedding", TASKS)  # an env's
    per_task(fn, {**obs, "embedding_table": obs["embedding_table"][:1]}, "embedding", TASKS)  # one task's
    few = {k: v[:TASKS] for k, v in obs.items() if k != "embedding_table"}  # no more rows than tasks
    per_task(fn, {**few, "embedding_table": obs["embedding_table"]}, "embedding", TASKS)
    assert seen == [rows, rows, TASKS]


USERS = ("agents.care.encoders", "agents.baselines.film", "agents.baselines.task_encoder")
"""The modules that encode a context with per_task."""


@pytest.mark.parametrize("preset", ["care-toy", "sac-me-toy", "care-mh-toy", "film-toy", "sac-te-toy"])
def test_an_update_learns_the_same_with_the_context_encoded_once_per_task(
    preset, small_spaces, fill, monkeypatch
):
    """Two agents from one seed on the same batches, one as the code runs (its context network once per
    task), the other with per_task replaced by the direct per-row form: the same losses and, after the
    updates, the same weights, to float rounding (the per-task path sums a task's row gradients before
    the context network's backward rather than inside it)."""
    agents = [make_agent(preset, *small_spaces, device="cpu", seed=3, **SMALL) for _ in range(2)]
    rows_seen: list[list[int]] = [[], []]
    for agent, seen in zip(agents, rows_seen):  # the context network: CARE's and FiLM's, or SAC + TE's
        enc = agent.encoder
        context_net = enc.context if hasattr(enc, "context") else enc.mlp
        context_net.register_forward_pre_hook(lambda _, args, seen=seen: seen.append(args[0].shape[0]))
    for seed in range(3):
        batch = sampled(small_spaces, fill, seed=seed)
        m_task = agents[0].update(batch)
        with monkeypatch.context() as patch:
            for module in USERS:
                patch.setattr(f"{module}.per_task", lambda fn, obs, key, n_tasks: fn(obs[key]))
            m_row = agents[1].update(batch)
        assert_same_metrics(m_task, m_row)
    rows = len(batch.task_id)
    assert rows > TASKS and set(rows_seen[0]) == {TASKS} and set(rows_seen[1]) == {rows}
    assert_same_weights(*agents)
