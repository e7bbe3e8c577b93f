"""The mechanism of each baseline of the CARE paper's tables, checked directly: PCGrad's projection and
per-task gradients, multi-head heads, FiLM's modulation, Soft-Mod's routing, independent per-task SAC."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from agents import make_agent
from agents.baselines.pcgrad import PCGrad, project_conflicting
from agents.baselines.single_task import SumOfTaskMeans, task_slots
from agents.common import ReplayBuffer
from agents.interpret import interpret
from agents.sac.parts import Loss

SMALL = {"hidden_dim": 16, "hidden_layers": 2, "batch_per_task": 6}


def small_agent(name, spaces_, seed=0, **changes):
    return make_agent(name, *spaces_, device="cpu", seed=seed, **{**SMALL, **changes})


def tensors(make_obs, tasks, seed=0) -> dict[str, torch.Tensor]:
    o = make_obs(np.random.default_rng(seed), tasks)
    return {
        "observation": torch.tensor(o["observation"], dtype=torch.float32),
        "task_id": torch.tensor(o["task_id"]),
        "embedding": torch.tensor(o["embedding"]),
    }


def filled(small_spaces, fill, tasks=None) -> ReplayBuffer:
    buf = ReplayBuffer(*small_spaces, capacity=400)
    fill(buf, np.random.default_rng(0), 10, tasks=tasks)
    return buf


def params(module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


# -- PCGrad ---------------------------------------------------------------------------------------


def test_projection_of_two_conflicting_tasks() -> None:
    g = torch.tensor([[1.0, 0.0], [-1.0, 1.0]])  # g1 . g2 = -1
    out = project_conflicting(g, torch.tensor([[1], [0]]))
    # g1 - (g1.g2 / |g2|^2) g2 = (1, 0) + (-1, 1) / 2; g2 - (g2.g1 / |g1|^2) g1 = (-1, 1) + (1, 0)
    torch.testing.assert_close(out, torch.tensor([[0.5, 0.5], [0.0, 1.0]]))
    assert (out[0] @ g[1]).abs() < 1e-6 and (out[1] @ g[0]).abs() < 1e-6  # no conflict left


def test_projection_leaves_non_conflicting_tasks_alone() -> None:
    g = torch.tensor([[1.0, 0.0, 2.0], [1.0, 1.0, 0.0], [0.0, 3.0, 1.0]])  # every dot product >= 0
    order = torch.tensor([[1, 2], [2, 0], [0, 1]])
    torch.testing.assert_close(project_conflicting(g, order), g)
    torch.testing.assert_close(project_conflicting(g[:2], torch.tensor([[1], [0]])), g[:2])


def test_projection_of_three_tasks_follows_the_order() -> None:
    g = torch.tensor([[1.0, 0.0, 0.0], [-1.0, 1.0, 0.0], [0.0, -1.0, 1.0]])
    # task 0 visits 1 then 2: (1,0,0) -> (.5,.5,0) [dot -1 with g1, |g1|^2 = 2] -> dot with g2 is -.5,
    #   |g2|^2 = 2 -> (.5,.25,.25); task 1 visits 0 then 2: (-1,1,0) -> (0,1,0) -> (0,.5,.5);
    # task 2 visits 0 (dot 0, untouched) then 1: dot -1 -> (0,-1,1) + (-1,1,0)/2 = (-.5,-.5,1)
    out = project_conflicting(g, torch.tensor([[1, 2], [0, 2], [0, 1]]))
    torch.testing.assert_close(out, torch.tensor([[0.5, 0.25, 0.25], [0.0, 0.5, 0.5], [-0.5, -0.5, 1.0]]))
    # the other order for task 0: g2 first (dot 0, untouched), then g1: (.5, .5, 0)
    out = project_conflicting(g, torch.tensor([[2, 1], [0, 2], [0, 1]]))
    torch.testing.assert_close(out[0], torch.tensor([0.5, 0.5, 0.0]))


def test_projection_in_the_gram_space_equals_the_papers_loop() -> None:
    """Algorithm 1 written out (a loop over tasks and over the others in order, on the vectors) gives
    the same projected gradients for random conflicting tasks."""
    gen = torch.Generator().manual_seed(3)
    n, dim = 5, 7
    g = torch.randn(n, dim, generator=gen, dtype=torch.float64)
    g[4] = 0.0  # a task without gradient projects nothing and is not changed
    order = torch.stack(
        [torch.tensor([j for j in torch.randperm(n, generator=gen).tolist() if j != i]) for i in range(n)]
    )
    expected = g.clone()
    for i in range(n):
        for j in order[i].tolist():
            dot = expected[i] @ g[j]
            if dot < 0:
                expected[i] -= dot / (g[j] @ g[j]) * g[j]
    assert (g[:4] @ g[:4].T).min() < 0
    torch.testing.assert_close(project_conflicting(g, order), expected)


def test_pcgrad_weights_the_seeds_of_a_batch_as_each_seed_alone() -> None:
    """K seeds' projections in one call (``seeds_task_weights``, batched seeds) equal each seed's own
    ``task_weights``: its own Gram matrix, its own generator's order, drawn as alone."""
    gen = torch.Generator().manual_seed(5)
    grads = torch.randn(3, 6, 11, generator=gen)
    gram = grads @ grads.transpose(1, 2)
    assert gram.min() < 0  # conflicting tasks: the order matters

    def rules():
        out = [PCGrad() for _ in range(3)]
        for seed, rule in enumerate(out):
            rule.seed(seed)
        return out

    together, alone = rules(), rules()
    for _ in range(2):  # and the next draw
        batched = PCGrad.seeds_task_weights(together, gram)
        each = torch.stack([rule.task_weights(g) for rule, g in zip(alone, gram)])
        torch.testing.assert_close(batched, each, rtol=0, atol=0)
    # the mean projected gradient of seed 0, computed from its weights, is the projection's mean
    order = rules()[0].orders(6)
    torch.testing.assert_close(
        PCGrad.seeds_task_weights(rules()[:1], gram[:1])[0] @ grads[0],
        project_conflicting(grads[0], order).mean(dim=0),
    )
    # another seed's order gives other weights
    assert not torch.equal(PCGrad.seeds_task_weights(rules()[1:2], gram[:1]), batched[:1])


def test_pcgrad_rule_gives_the_mean_of_projected_per_task_gradients() -> None:
    """The vmapped per-task gradients, projected, averaged, equal a per-task autograd loop; an input
    that requires grad gets the plain gradient of the batch mean."""
    gen = torch.Generator().manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 5), nn.ReLU(), nn.Linear(5, 1))
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=gen))
    n, b = 3, 4
    task = torch.arange(n).repeat_interleave(b)
    x = torch.randn(n * b, 3, generator=gen)
    y = torch.tensor([20.0, -20.0, 5.0])[task]  # tasks pulling the output apart: conflicting gradients
    z = torch.randn(n * b, 3, generator=gen).requires_grad_()

    def fn(inp):
        out = net(inp["x"] + inp["z"]).squeeze(-1)
        return (out - inp["y"]) ** 2, {"out": out}

    rule, twin = PCGrad(), PCGrad()
    rule.seed(5)
    twin.seed(5)
    losses, aux = rule.backward(Loss("critic", fn, {"x": x, "y": y, "z": z}, net, task))

    per_task = []
    for t in range(n):
        rows = task == t
        grads = torch.autograd.grad(
            fn({"x": x[rows], "y": y[rows], "z": z[rows].detach()})[0].mean(), net.parameters()
        )
        per_task.append(torch.cat([g.reshape(-1) for g in grads]))
    g = torch.stack(per_task)
    assert (g @ g.T).min() < 0, "the example must have conflicting tasks"
    expected = project_conflicting(g, twin.orders(n)).mean(0)
    torch.testing.assert_close(torch.cat([p.grad.reshape(-1) for p in net.parameters()]), expected)
    assert not torch.allclose(expected, g.mean(0))  # the projection changed something

    z_ref = z.detach().clone().requires_grad_()
    fn({"x": x, "y": y, "z": z_ref})[0].mean().backward()
    torch.testing.assert_close(z.grad, z_ref.grad)
    torch.testing.assert_close(losses, fn({"x": x, "y": y, "z": z})[0].detach())
    assert aux["out"].shape == (n * b,)


def test_pcgrad_orders_are_random_per_update_seeded_and_checkpointed() -> None:
    a, b = PCGrad(), PCGrad()
    a.seed(1)
    b.seed(1)
    first = a.orders(5)
    assert sorted(first[2].tolist()) == [0, 1, 3, 4]  # a permutation of the other tasks
    torch.testing.assert_close(first, b.orders(5))
    state = a.state_dict()
    nxt = a.orders(5)
    assert not torch.equal(first, nxt)  # a fresh order every update
    b.load_state_dict(state)
    torch.testing.assert_close(b.orders(5), nxt)
    a.seed(2)
    assert not all(torch.equal(a.orders(5), o) for o in (first, nxt))


def test_pcgrad_refuses_a_batch_that_is_not_stratified() -> None:
    net = nn.Linear(2, 1)
    task = torch.tensor([0, 0, 1])

    def fn(inp):
        return net(inp["x"]).squeeze(-1), {}

    with pytest.raises(ValueError, match="same number of samples"):
        PCGrad().backward(Loss("critic", fn, {"x": torch.zeros(3, 2)}, net, task))


def test_pcgrad_networks_have_five_layers_of_400() -> None:
    from agents import PRESETS

    cfg = PRESETS["pcgrad-mt10"]
    assert (cfg.hidden_layers, cfg.hidden_dim) == (5, 400)


# -- multi-head SAC -------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["mh-sac-toy", "care-mh-toy"])
def test_a_head_gets_gradient_only_from_its_own_tasks_samples(name, small_spaces, make_obs) -> None:
    agent = small_agent(name, small_spaces)
    obs = tensors(make_obs, [1, 1, 1])
    z = agent.encoder(obs).detach()
    mean, log_std = agent.actor(z, obs["task_id"])
    q = agent.critic(z, torch.zeros(3, 2), obs["task_id"])
    (mean.sum() + log_std.sum() + q.sum()).backward()
    actor_out = agent.actor.trunk[-1].weight.grad.view(4, 4, -1)  # (head, 2|A|, hidden)
    critic_out = agent.critic.q.layers[-1].weight.grad  # (critic, hidden, head)
    for head in range(4):
        assert bool(actor_out[head].abs().sum() > 0) == (head == 1)
        assert bool(critic_out[:, :, head].abs().sum() > 0) == (head == 1)
    # the same state read through another task's head gives another action and Q
    other = {**obs, "task_id": torch.tensor([2, 2, 2])}
    assert not torch.allclose(agent.actor(z, other["task_id"])[0], mean)


def test_an_update_leaves_the_heads_of_absent_tasks_unchanged(small_spaces, fill) -> None:
    agent = small_agent("mh-sac-toy", small_spaces)
    before_a = agent.actor.trunk[-1].weight.detach().clone().view(4, 4, -1)
    before_c = agent.critic.q.layers[-1].weight.detach().clone()
    agent.update(filled(small_spaces, fill, tasks=[0, 2]).sample(np.random.default_rng(1), 6))
    after_a = agent.actor.trunk[-1].weight.detach().view(4, 4, -1)
    after_c = agent.critic.q.layers[-1].weight.detach()
    for head in range(4):
        assert torch.equal(after_a[head], before_a[head]) is (head in (1, 3))
        assert torch.equal(after_c[..., head], before_c[..., head]) is (head in (1, 3))


# -- FiLM -----------------------------------------------------------------------------------------


def test_film_scale_and_shift_change_with_the_context(small_spaces, make_obs, fill) -> None:
    agent = small_agent("film-toy", small_spaces)
    enc = agent.encoder
    obs = tensors(make_obs, [0, 1, 2, 3])
    film = enc.modulation(enc.context(enc.context_input(obs["embedding"])))
    assert [g.shape for g, _ in film] == [(4, 50), (4, 50)] and len(film) == 2
    for gamma, beta in film:  # each row is a task: different contexts, different scale and shift
        assert not torch.allclose(gamma[0], gamma[1]) and not torch.allclose(beta[0], beta[1])
    # the same states under another task's context are encoded differently
    swapped = {**obs, "embedding": obs["embedding"].roll(1, dims=0)}
    assert not torch.allclose(enc.parts(obs)["z_enc"], enc.parts(swapped)["z_enc"])
    # and the FiLM generator is trained by the update
    before = params(enc.film)
    agent.update(filled(small_spaces, fill).sample(np.random.default_rng(1), 6))
    assert all(not torch.equal(a, b) for a, b in zip(before, enc.film.parameters()))


def test_film_with_an_identity_modulation_is_the_plain_encoder(small_spaces, make_obs) -> None:
    agent = small_agent("film-toy", small_spaces)
    enc = agent.encoder
    with torch.no_grad():
        enc.film.weight.zero_()
        enc.film.bias.zero_()  # gamma = 1, beta = 0
    obs = tensors(make_obs, [0, 1])
    x = obs["observation"]
    expected = enc.layers[1](torch.relu(enc.layers[0](x)))
    torch.testing.assert_close(enc.parts(obs)["z_enc"], expected)


# -- Soft Modularization --------------------------------------------------------------------------


def test_soft_mod_routing_is_normalised_and_differs_between_tasks(small_spaces, make_obs) -> None:
    agent = small_agent("soft-mod-toy", small_spaces, module_dim=8)
    net = agent.actor.net
    x = tensors(make_obs, [0] * 5)["observation"]
    weights = {t: net.routing(x, torch.full((5,), t)) for t in range(4)}
    assert len(weights[0]) == 3  # 4 layers of modules, 3 connections
    for w in weights[0]:
        assert w.shape == (5, 4, 4) and (w >= 0).all()
        torch.testing.assert_close(w.sum(-1), torch.ones(5, 4))
    for t in (1, 2, 3):  # the same states, another task: other routes and another output
        assert all(not torch.allclose(a, b) for a, b in zip(weights[0], weights[t]))
        assert not torch.allclose(net(x, torch.zeros(5, dtype=torch.long)), net(x, torch.full((5,), t)))


def test_soft_mod_output_is_the_routed_sum_of_modules(small_spaces, make_obs) -> None:
    """With every route on module 0, the network is the chain of each layer's module 0, then the mean
    of the last layer's modules (all reading the previous module 0)."""
    agent = small_agent("soft-mod-toy", small_spaces, module_dim=8)
    net = agent.actor.net
    x, task = tensors(make_obs, [0, 3])["observation"], torch.tensor([0, 3])
    one_route = [torch.zeros(2, 4, 4).index_fill_(2, torch.tensor([0]), 1.0)] * 3
    net.routing = lambda x, task: one_route  # an instance attribute shadows the method
    first, *middle, last = net.layers
    g = torch.relu(net.embed(x)) @ first.weight[0] + first.bias[0]
    for layer in middle:
        g = torch.relu(g) @ layer.weight[0] + layer.bias[0]
    out = torch.stack([torch.relu(g) @ last.weight[i] + last.bias[i] for i in range(4)]).mean(0)
    torch.testing.assert_close(net(x, task), net.head(torch.relu(out)))


# -- one SAC agent per task -----------------------------------------------------------------------


def test_task_slots_place_every_sample_in_its_tasks_row() -> None:
    task = torch.tensor([2, 0, 2, 2, 0])
    slot, m = task_slots(task, 3)
    assert m == 3 and slot.tolist() == [6, 0, 7, 8, 1]


def test_single_task_agents_share_no_parameter(small_spaces, make_obs, fill) -> None:
    agent = small_agent("sac-single-toy", small_spaces)
    n = 4
    for name, p in agent.nets.named_parameters():  # every parameter is per task (x 2 for the critics)
        assert p.shape[0] in (n, 2 * n), name
    obs = tensors(make_obs, [1, 1, 1])
    z = agent.encoder(obs)
    mean, log_std = agent.actor(z, obs["task_id"])
    q = agent.critic(z, torch.zeros(3, 2), obs["task_id"])
    (mean.sum() + log_std.sum() + q.sum()).backward()
    for name, p in agent.nets.named_parameters():
        members = p.grad.view(-1, n, *p.shape[1:]).abs().flatten(2).sum(-1)  # (critic, task)
        assert (members[:, 1] > 0).all() and (members[:, [0, 2, 3]] == 0).all(), name
    # an update on tasks 0 and 2 moves only their networks
    agent.nets.zero_grad(set_to_none=True)
    before = {k: v.clone() for k, v in agent.nets.state_dict().items()}
    agent.update(filled(small_spaces, fill, tasks=[0, 2]).sample(np.random.default_rng(1), 6))
    for k, v in agent.nets.state_dict().items():
        moved = (v != before[k]).view(-1, n, *v.shape[1:]).flatten(2).any(-1).any(0)
        assert moved.tolist() == [True, False, True, False], k


def test_single_task_gradient_is_that_of_an_independent_agent(small_spaces, make_obs) -> None:
    """Each task's critic slice gets the gradient a single-task SAC critic with the same weights gets
    from the task's own samples (their mean loss at full weight)."""
    agent = small_agent("sac-single-toy", small_spaces)
    one = make_agent("sac-toy", *small_spaces, device="cpu", seed=0, **SMALL, task_input="none")
    t, n = 2, 4
    with torch.no_grad():
        for mine, theirs in zip(agent.critic.net.net.layers, one.critic.q.layers):
            theirs.weight.copy_(mine.weight.view(2, n, *mine.weight.shape[1:])[:, t])
            theirs.bias.copy_(mine.bias.view(2, n, *mine.bias.shape[1:])[:, t])
    obs = tensors(make_obs, [0, 0, 2, 2, 2, 3])
    action, target = torch.randn(6, 2), torch.randn(6)

    def loss_of(critic):
        def fn(x):
            q = critic(x["z"], x["action"], x["task"])
            return 0.5 * (q - x["target"]).pow(2).sum(0), {}

        return fn

    x = {"z": obs["observation"], "action": action, "target": target, "task": obs["task_id"]}
    SumOfTaskMeans(n).backward(Loss("critic", loss_of(agent.critic), x, agent.critic, obs["task_id"]))
    rows = obs["task_id"] == t
    x_t = {k: v[rows] for k, v in x.items()}
    loss_of(one.critic)(x_t)[0].mean().backward()
    for mine, theirs in zip(agent.critic.net.net.layers, one.critic.q.layers):
        torch.testing.assert_close(
            mine.weight.grad.view(2, n, *mine.weight.shape[1:])[:, t], theirs.weight.grad
        )
    # and the outputs agree too
    z = obs["observation"][rows]
    torch.testing.assert_close(agent.critic(z, action[rows], x_t["task"]), one.critic(z, action[rows]))


# -- CARE's ablations -----------------------------------------------------------------------------


def test_sac_me_attention_reads_the_task_id_not_the_language_embedding(small_spaces, make_obs) -> None:
    agent = small_agent("sac-me-toy", small_spaces, n_experts=3)
    enc = agent.encoder
    obs = tensors(make_obs, [0, 1, 2, 3])
    parts = enc.parts(obs)
    assert isinstance(enc.context_input[0], nn.Embedding)
    # another language embedding (here: another task's, or noise) changes nothing
    for emb in (obs["embedding"].roll(1, dims=0), torch.randn(4, 8)):
        other = enc.parts({**obs, "embedding": emb})
        torch.testing.assert_close(other["weights"], parts["weights"])
        torch.testing.assert_close(other["z"], parts["z"])
    # the same states and embeddings under other task ids are weighted differently
    relabelled = enc.parts({**obs, "task_id": obs["task_id"].roll(1)})
    assert not torch.allclose(relabelled["weights"], parts["weights"])
    # CARE itself does read the embedding
    care = small_agent("care-toy", small_spaces, n_experts=3).encoder
    assert not torch.allclose(
        care.parts({**obs, "embedding": obs["embedding"].roll(1, dims=0)})["weights"],
        care.parts(obs)["weights"],
    )


def test_sac_metadata_is_the_context_path_with_one_encoder(small_spaces, make_obs) -> None:
    agent = small_agent("sac-metadata-toy", small_spaces)
    parts = agent.encoder.parts(tensors(make_obs, [0, 1, 2, 3]))
    assert parts["z_experts"].shape[0] == 1
    torch.testing.assert_close(parts["weights"], torch.ones(4, 1))
    torch.testing.assert_close(parts["z_enc"], parts["z_experts"][0])  # the toy preset has no mixture MLP


def test_care_manual_weights_only_the_listed_encoders(make_obs) -> None:
    import gymnasium as gym

    import bcmdp
    from agents.care.manual import MT10_ENCODERS, mapping_weights

    envs = gym.make_vec("bcmdp/Toy-v0")
    agent = make_agent(
        "care-manual-toy", envs.single_observation_space, envs.single_action_space, device="cpu"
    )
    obs, _ = envs.reset(seed=0)
    envs.close()
    t = {k: torch.as_tensor(np.asarray(v)) for k, v in obs.items()}
    t["observation"] = t["observation"].float()
    weights = agent.encoder.parts(t)["weights"]
    tasks = bcmdp.get_suite("Toy").tasks
    for row, task_id in zip(weights, t["task_id"].tolist()):
        skill, colour = tasks[task_id].split("-")
        listed = {
            ("reach", "halfway", "mirror").index(skill),
            3 + ("red", "green", "blue", "yellow").index(colour),
        }
        for encoder in range(7):
            assert row[encoder].item() == (0.5 if encoder in listed else 0.0)
    # the MT10 map is the paper's table: every task on its skill and object encoders, nothing else
    w = mapping_weights("mt10")
    mt10 = bcmdp.get_suite("MT10").tasks
    assert w.shape == (10, 9) and np.allclose(w.sum(1), 1.0)
    assert set(np.flatnonzero(w[mt10.index("drawer-open")])) == {1, 2, 4}  # open, push, drawer
    assert set(np.flatnonzero(w[mt10.index("reach")])) == {3, 5}  # remaining skills, goal
    for encoder, (_, members) in enumerate(MT10_ENCODERS):
        assert {mt10[i] for i in np.flatnonzero(w[:, encoder])} == set(members)
    # the map is fixed: the update cannot move it, and the weights do not depend on the context
    assert "manual_weights" not in dict(agent.encoder.named_parameters())
    moved = agent.encoder.parts({**t, "embedding": t["embedding"].roll(1, dims=0)})["weights"]
    torch.testing.assert_close(moved, weights)
    # and the interpretability readout shows the map, task by task
    data = interpret(agent, bcmdp.get_suite("Toy"))
    np.testing.assert_allclose(np.asarray(data["attention"]), mapping_weights("toy"))


def test_care_manual_refuses_a_suite_it_has_no_map_for(small_spaces) -> None:
    with pytest.raises(ValueError, match="maps 12 tasks; this suite has 4"):
        small_agent("care-manual-toy", small_spaces)
    with pytest.raises(ValueError, match="n_experts=9"):
        make_agent("care-manual-mt10", *small_spaces, n_experts=6)


def test_care_ablation_presets_are_the_appendix_table() -> None:
    from agents import PRESETS

    assert PRESETS["care-k2-mt10"].n_experts == 2 and PRESETS["care-k10-mt10"].n_experts == 10
    for active in (2, 4, 6, 8):
        cfg = PRESETS[f"care-k10-top{active}-mt10"]
        assert (cfg.n_experts, cfg.top_k) == (10, active)
    assert PRESETS["care-mh-mt50"].multi_head and PRESETS["care-mh-mt50"].n_experts == 10
