"""The stratified multi-task replay buffer."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents.common import ReplayBuffer


def test_stores_task_ids_not_embeddings(small_spaces, fill, table) -> None:
    buf = ReplayBuffer(*small_spaces, capacity=400)
    fill(buf, np.random.default_rng(0), 10)
    # no per-transition embedding array: the only embedding storage is the (n_tasks, D) table
    per_transition = [a for a in (buf.state, buf.next_state, buf.action, buf.reward, buf.done)]
    assert all(table.shape[1] not in a.shape for a in per_transition)
    assert buf.embedding_table.shape == table.shape
    np.testing.assert_array_equal(buf.embedding_table, table)
    batch = buf.sample(np.random.default_rng(1), 5)
    np.testing.assert_array_equal(batch.obs["embedding"].numpy(), table[batch.task_id.numpy()])
    assert "GiB" in buf.summary() or "MiB" in buf.summary()
    assert buf.nbytes == sum(a.nbytes for a in per_transition) + buf.embedding_table.nbytes


def test_samples_batch_per_task_from_each_task(small_spaces, fill) -> None:
    buf = ReplayBuffer(*small_spaces, capacity=400)
    fill(buf, np.random.default_rng(0), 20)
    batch = buf.sample(np.random.default_rng(1), 16)
    assert len(batch) == 4 * 16
    assert np.bincount(batch.task_id.numpy(), minlength=4).tolist() == [16, 16, 16, 16]
    assert batch.obs["observation"].dtype == torch.float32 and batch.obs["observation"].shape == (64, 6)
    assert batch.action.shape == (64, 2) and batch.reward.shape == (64,) and batch.done.shape == (64,)


def test_rows_stay_with_their_task(small_spaces, make_obs) -> None:
    """A stored state comes back with its own task id, action and reward (rows are not mixed)."""
    buf = ReplayBuffer(*small_spaces, capacity=400)
    rng = np.random.default_rng(0)
    for step in range(30):
        tasks = np.array([0, 1, 2, 3, 1, 1])  # copies per task in one add
        obs = make_obs(rng, tasks)
        obs["observation"][:, 0] = tasks  # tag each row with its task ...
        obs["observation"][:, 1] = step  # ... and its step
        buf.add(obs, np.tile(tasks[:, None], 2), tasks * 10.0, obs, np.zeros(6))
    assert buf.size.tolist() == [30, 90, 30, 30]
    b = buf.sample(np.random.default_rng(2), 50)
    t = b.task_id.numpy()
    np.testing.assert_array_equal(b.obs["observation"][:, 0].numpy(), t)
    np.testing.assert_array_equal(b.action[:, 0].numpy(), t)
    np.testing.assert_array_equal(b.reward.numpy(), t * 10.0)


def test_ring_overwrites_oldest_per_task(small_spaces, make_obs) -> None:
    buf = ReplayBuffer(*small_spaces, capacity=40)  # 10 per task
    rng = np.random.default_rng(0)
    for step in range(25):
        obs = make_obs(rng, [2])
        obs["observation"][:, 0] = step
        buf.add(obs, np.zeros((1, 2)), np.zeros(1), obs, np.zeros(1))
    assert buf.size[2] == 10 and buf.size.sum() == 10
    assert sorted(buf.state[2, :, 0].tolist()) == list(range(15, 25))


def test_only_present_tasks_are_sampled_and_invalid_rows_skipped(small_spaces, fill, make_obs) -> None:
    buf = ReplayBuffer(*small_spaces, capacity=400)
    fill(buf, np.random.default_rng(0), 5, tasks=[1, 3])  # a zero-shot train split: a subset of ids
    buf.add(
        make_obs(np.random.default_rng(1), [0, 1]),
        np.zeros((2, 2)),
        np.zeros(2),
        make_obs(np.random.default_rng(2), [0, 1]),
        np.zeros(2),
        valid=np.array([False, True]),
    )
    assert buf.tasks_present.tolist() == [1, 3]
    assert buf.size.tolist() == [0, 6, 0, 5]
    b = buf.sample(np.random.default_rng(3), 7)
    assert sorted(set(b.task_id.tolist())) == [1, 3] and len(b) == 14


def test_state_dict_round_trip(small_spaces, fill) -> None:
    a = ReplayBuffer(*small_spaces, capacity=400)
    fill(a, np.random.default_rng(0), 30)
    b = ReplayBuffer(*small_spaces, capacity=400)
    b.load_state_dict(a.state_dict())
    x, y = a.sample(np.random.default_rng(5), 8), b.sample(np.random.default_rng(5), 8)
    for k in ("observation", "embedding", "task_id"):
        torch.testing.assert_close(x.obs[k], y.obs[k])
        torch.testing.assert_close(x.next_obs[k], y.next_obs[k])
    torch.testing.assert_close(x.action, y.action)
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(*small_spaces, capacity=800).load_state_dict(a.state_dict())
