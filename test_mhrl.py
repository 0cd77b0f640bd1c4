"""Tests of mhrl.py: each checks one property the paper (or the authors' runs) states.

Run from this directory with `pytest`. The suite is sized for two shared CPU cores: tiny networks
everywhere except where a default size is the point of the test.
"""
import csv
import os
import re

import numpy as np
import pytest
import torch

import mhrl

torch.set_num_threads(1)

HERE = os.path.dirname(os.path.abspath(__file__))
TINY = ["--cycles", "2", "--episodes", "2", "--updates", "3", "--batch-size", "32", "--eval-episodes", "2",
        "--hidden", "32", "--threads", "1"]
TIMING_COLUMNS = {"collect_seconds", "update_seconds", "eval_seconds", "epoch_seconds", "wall_seconds"}


# --------------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------------
def env_info(state_dim=6, goal_dim=3, action_dim=2, horizon=10, has_quadrants=False) -> mhrl.EnvInfo:
    """A made-up task description, so that an Agent can be built without an environment."""
    return mhrl.EnvInfo(env_id="synthetic", state_dim=state_dim, goal_dim=goal_dim, action_dim=action_dim,
                        max_action=1.0, horizon=horizon, reward_shift=0.0, success_key="is_success",
                        has_quadrants=has_quadrants)


def tiny_settings(**overrides) -> mhrl.Settings:
    base = dict(hidden=32, metric_dim=8, asym_heads=8, small_hidden=8, capable_hidden=32, capable_layers=2,
                batch_size=64, buffer_size=1000, lr=1e-3)
    base.update(overrides)
    return mhrl.Settings(**base)


def random_networks(seed, S=6, G=3, A=2, d=32, experts=1, critic="mrn"):
    """Critic, worker, planner and decoder with random weights (a random planner: any output)."""
    torch.manual_seed(seed)
    if critic == "mrn":
        net = mhrl.MRNCritic(S, A, G, hidden=d, metric_dim=8, asym_heads=8)
    else:
        net = mhrl.ConcatCritic(S, A, G, hidden=d)
    worker = mhrl.Worker(S, G, A, [16], experts=experts)
    planner = mhrl.Planner(d, d)
    decoder = mhrl.Decoder(d, G, d)
    return net, worker, planner, decoder


def synthetic_batch(info: mhrl.EnvInfo, B: int, seed: int):
    """A HER minibatch and a triplet batch of random numbers with the shapes Agent.update expects."""
    rng = np.random.default_rng(seed)
    S, G, A = info.state_dim, info.goal_dim, info.action_dim

    def f(*shape):
        return rng.standard_normal(shape).astype(np.float32)
    batch = {"state": f(B, S), "next_state": f(B, S), "goal": f(B, G),
             "action": np.clip(f(B, A), -1, 1), "reward": -(rng.random(B) < 0.7).astype(np.float32)}
    triplets = {"state_i": f(B, S), "state_j": f(B, S), "action_i": np.clip(f(B, A), -1, 1),
                "action_j": np.clip(f(B, A), -1, 1), "goal_j": f(B, G), "goal_k": f(B, G),
                "span": rng.integers(2, 10, B).astype(np.float32)}
    return batch, triplets


def snapshot(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def unchanged(module: torch.nn.Module, before: list[torch.Tensor]) -> bool:
    return all(torch.equal(p, q) for p, q in zip(module.parameters(), before))


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def run_main(capsys, args):
    """mhrl.main in-process: (return code, stdout, stderr)."""
    rc = mhrl.main(args)
    out, err = capsys.readouterr()
    return rc, out, err


# --------------------------------------------------------------------------------------------------
# 1. MRN critic (Sec. 3.4): -Q is a quasipseudometric for any weights
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_mrn_distance_is_nonnegative_zero_on_diagonal_and_satisfies_triangle_inequality(seed):
    """d >= 0, d(z, z) = 0 and d(a, c) <= d(a, b) + d(b, c) for random latents and random weights."""
    torch.manual_seed(seed)
    critic = mhrl.MRNCritic(5, 2, 3, hidden=32, metric_dim=8, asym_heads=8)
    with torch.no_grad():
        for p in critic.parameters():  # weights far from the default init, to cover "any weights"
            p.normal_(0.0, 0.5 + seed)
        a, b, c = (3.0 * torch.randn(4000, 32) for _ in range(3))
        a[:1000] = a[:1000].relu()  # encoder latents are non-negative (LayerNorm + ReLU)
        d_ab, d_bc, d_ac = critic.latent_distance(a, b), critic.latent_distance(b, c), critic.latent_distance(a, c)
        assert (d_ab >= 0).all() and (d_ac >= 0).all()
        assert torch.equal(critic.latent_distance(a, a), torch.zeros(len(a)))
        slack = d_ab + d_bc - d_ac
        assert (slack >= -1e-5 * (1.0 + d_ac)).all(), f"triangle inequality broken by {-slack.min():.3g}"
        # The bound is not vacuous: some triples come close to equality (relative slack < 50%).
        assert (slack / (d_ab + d_bc)).min() < 0.5


def test_mrn_distance_can_be_asymmetric_and_only_through_its_asymmetric_heads():
    """d(a, b) != d(b, a) for a concrete pair; the symmetric part phi is symmetric, the gap is h's."""
    torch.manual_seed(0)
    critic = mhrl.MRNCritic(5, 2, 3, hidden=32, metric_dim=8, asym_heads=8)
    with torch.no_grad():
        a, b = torch.randn(1, 32).relu(), torch.randn(1, 32).relu()
        (phi_a, h_a), (phi_b, h_b) = critic.heads(a), critic.heads(b)
        d_ab, d_ba = critic.latent_distance(a, b).item(), critic.latent_distance(b, a).item()
        sym = torch.linalg.vector_norm(phi_a - phi_b).item()
        asym_ab, asym_ba = (h_a - h_b).relu().max().item(), (h_b - h_a).relu().max().item()
    assert abs(d_ab - d_ba) > 1e-3, (d_ab, d_ba)
    assert d_ab == pytest.approx(sym + asym_ab, rel=1e-6) and d_ba == pytest.approx(sym + asym_ba, rel=1e-6)
    assert d_ab - d_ba == pytest.approx(asym_ab - asym_ba, abs=1e-5)


# --------------------------------------------------------------------------------------------------
# 2. The N-hop objective (Eq. 8) is bounded by the direct path (Eq. 9 applied N times)
# --------------------------------------------------------------------------------------------------
def direct_value(critic, worker, planner, decoder, state, goal, hops, quadrant=None, first_context=None):
    """Q(z1, z_w^(0)) with z1 = e1(s, pi_ll(s, D(z_w^(N)))), the context planner_objective ends with."""
    waypoints, subgoal = mhrl.refine_waypoints(critic, worker, planner, decoder, state, goal, quadrant, hops,
                                               first_context=first_context)
    z1_final = critic.encode_state_action(state, worker(state, subgoal, quadrant))
    return -critic.latent_distance(z1_final, waypoints[0])


@pytest.mark.parametrize("hops", [1, 2, 4])
def test_n_hop_objective_never_exceeds_direct_q(hops):
    """planner_objective <= Q(z1_final, z_w^(0)) for random nets, before and after training the planner."""
    for seed in range(3):
        critic, worker, planner, decoder = random_networks(seed)
        state, goal = torch.randn(512, 6), torch.randn(512, 3)
        first_context = critic.encode_state_action(state, worker(state, goal)).detach()
        optimiser = torch.optim.Adam(planner.parameters(), lr=1e-2)
        for step in range(31):
            with mhrl.frozen(critic, worker, decoder):
                objective = mhrl.planner_objective(critic, worker, planner, decoder, state, goal, None, hops,
                                                   first_context=first_context)
            if step % 10 == 0:  # the bound holds whatever the planner outputs, trained or not
                with torch.no_grad():
                    bound = direct_value(critic, worker, planner, decoder, state, goal, hops,
                                         first_context=first_context)
                excess = objective.detach() - bound
                assert (excess <= 1e-5 * (1.0 + bound.abs())).all(), f"seed {seed}, step {step}: {excess.max()}"
            optimiser.zero_grad()
            (-objective.mean()).backward()
            optimiser.step()


def adversarial_excess(critic_kind: str) -> float:
    """max over a batch of J - Q_direct after choosing the critic's distance weights to maximise it."""
    critic, worker, planner, decoder = random_networks(0, critic=critic_kind)
    state, goal = torch.randn(256, 6), torch.randn(256, 3)
    heads = critic.f if critic_kind == "concat" else torch.nn.ModuleList([critic.phi, critic.h])
    optimiser = torch.optim.Adam(heads.parameters(), lr=1e-2)
    for step in range(101):
        excess = (mhrl.planner_objective(critic, worker, planner, decoder, state, goal, None, 2)
                  - direct_value(critic, worker, planner, decoder, state, goal, 2))
        if step == 100:
            return excess.max().item()
        optimiser.zero_grad()
        (-excess.mean()).backward()
        optimiser.step()


def test_concat_critic_does_not_bound_the_n_hop_objective_but_mrn_does():
    """Weights chosen to push J above the direct Q succeed for the Eq. (10) critic, never for MRN."""
    assert adversarial_excess("concat") > 0.1
    assert adversarial_excess("mrn") <= 1e-4


# --------------------------------------------------------------------------------------------------
# 3. Trajectory regulariser L_Delta (Eq. 2)
# --------------------------------------------------------------------------------------------------
def test_trajectory_regulariser_is_zero_when_q_is_additive_along_the_path():
    """L_Delta = 0 when q_ij + q_jk == q_ik for every triplet, whatever the spans."""
    q_ij, q_jk = -torch.tensor([1.0, 2.5, 0.0, 7.0]), -torch.tensor([3.0, 0.5, 4.0, 2.0])
    span = torch.tensor([2.0, 3.0, 10.0, 48.0])
    assert mhrl.trajectory_regulariser(q_ij, q_jk, q_ij + q_jk, span).item() == 0.0


def test_trajectory_regulariser_matches_hand_computation_with_squared_span_denominator():
    """L_Delta = mean((q_ij + q_jk - q_ik)^2 / (k - i)^2), checked on three triplets by hand."""
    q_ij, q_jk, q_ik = torch.tensor([-1.0, -2.0, -4.0]), torch.tensor([-3.0, -1.0, -4.0]), torch.tensor([-3.0, -5.0, -5.0])
    span = torch.tensor([2.0, 5.0, 3.0])
    # residuals -1, 2, -3 -> 1/4, 4/25, 9/9 -> mean (0.25 + 0.16 + 1) / 3
    assert mhrl.trajectory_regulariser(q_ij, q_jk, q_ik, span).item() == pytest.approx((0.25 + 0.16 + 1.0) / 3)


# --------------------------------------------------------------------------------------------------
# 4. HER 'future' relabelling, with rewards from the real env's compute_reward
# --------------------------------------------------------------------------------------------------
def coded_episodes(n, T, state_dim, goal_dim, action_dim, spacing):
    """Episodes whose every entry names where it came from: achieved_goal[e, t] = (e, spacing * t, 0...),
    the desired goal is (e, -100 - t, 7...), state[e, t] = (e, t, ...), action[e, t] = (e, t) / 1000."""
    e, t = np.meshgrid(np.arange(n), np.arange(T + 1), indexing="ij")
    achieved = np.zeros((n, T + 1, goal_dim), np.float32)
    achieved[..., 0], achieved[..., 1] = e, spacing * t
    goal = np.full((n, T, goal_dim), 7.0, np.float32)
    goal[..., 0], goal[..., 1] = e[:, :T], -100.0 - t[:, :T]
    state = np.zeros((n, T + 1, state_dim), np.float32)
    state[..., 0], state[..., 1] = e, t
    action = np.zeros((n, T, action_dim), np.float32)
    action[..., 0], action[..., 1] = e[:, :T] / 1000, t[:, :T] / 1000
    return {"state": state, "achieved_goal": achieved, "goal": goal, "action": action}


@pytest.mark.parametrize("env_id, shift", [("FetchPush-v4", 0.0), ("PointMaze_Medium_Diverse_GR-v3", -1.0)])
def test_her_relabels_with_later_achieved_goals_of_the_same_episode_and_env_rewards(env_id, shift):
    """HER goals come from t' in t+1..T of the same episode, with probability ~relabel_prob, and the
    reward is the env's compute_reward of (achieved goal at t+1, goal), shifted to {-1, 0}."""
    trainer = mhrl.Trainer(tiny_settings(env=env_id))
    info = trainer.info
    spacing = 0.03 if env_id.startswith("Fetch") else 0.3  # success radius 0.05 / 0.45: t+1 and t+2 succeed
    n, T = 6, 12
    episodes = coded_episodes(n, T, info.state_dim, info.goal_dim, info.action_dim, spacing)
    rng = np.random.default_rng(0)
    batch = mhrl.sample_her_transitions(episodes, n, 20000, rng, 0.8, trainer.reward_fn)
    episode, t, goal = batch["episode"], batch["t"], batch["goal"]
    # Transitions are (s_t, a_t, s_{t+1}) of one episode.
    np.testing.assert_array_equal(batch["state"][:, :2], np.stack([episode, t], 1))
    np.testing.assert_array_equal(batch["next_state"][:, :2], np.stack([episode, t + 1], 1))
    np.testing.assert_allclose(batch["action"][:, :2] * 1000, np.stack([episode, t], 1), atol=1e-3)
    relabelled = goal[:, 1] > -50
    assert abs(relabelled.mean() - 0.8) < 0.03
    # Relabelled goals: an achieved goal of the same episode, from a later step t' in t+1..T.
    np.testing.assert_array_equal(goal[:, 0], episode)
    future_t = np.rint(goal[relabelled, 1] / spacing).astype(int)
    np.testing.assert_allclose(goal[relabelled, 1], spacing * future_t, atol=1e-5)
    t_relabelled = t[relabelled]
    assert (future_t >= t_relabelled + 1).all() and (future_t <= T).all()
    assert (future_t == T).any() and (future_t == t_relabelled + 1).any()  # both ends are drawn
    np.testing.assert_array_equal(goal[relabelled, 2:], 0.0)
    # The others keep the episode's own goal at t.
    np.testing.assert_array_equal(goal[~relabelled, 1], -100.0 - t[~relabelled])
    # Rewards: the real env's compute_reward, shifted so that success is 0 and failure -1.
    env = mhrl.import_gymnasium().make(env_id)
    next_achieved = episodes["achieved_goal"][episode, t + 1]
    expected = np.asarray(env.unwrapped.compute_reward(next_achieved, goal, None), np.float64) + shift
    np.testing.assert_array_equal(batch["reward"], expected.astype(np.float32))
    assert set(np.unique(batch["reward"])) == {-1.0, 0.0}
    # Relabelling with the very next achieved goal (t' = t + 1) is a success by construction.
    assert (batch["reward"][relabelled][future_t == t_relabelled + 1] == 0).all()
    env.close()


# --------------------------------------------------------------------------------------------------
# 5. Triplets for L_Delta
# --------------------------------------------------------------------------------------------------
def test_triplets_are_ordered_time_steps_of_one_episode_with_its_achieved_goals():
    """i < j < k <= T - 1 in one episode, span = k - i, goals = achieved goals at j and k of that episode."""
    n, T = 7, 50
    episodes = coded_episodes(n, T, 4, 2, 2, spacing=1.0)
    triplets = mhrl.sample_triplets(episodes, n, 20000, np.random.default_rng(0))
    e, i, j, k = triplets["episode"], triplets["i"], triplets["j"], triplets["k"]
    assert ((0 <= i) & (i < j) & (j < k) & (k <= T - 1)).all()
    np.testing.assert_array_equal(triplets["span"], (k - i).astype(np.float32))
    assert set(np.unique(k - i)) == set(range(2, T))  # every span in {2, ..., T-1}
    np.testing.assert_array_equal(triplets["goal_j"], np.stack([e, j], 1).astype(np.float32))
    np.testing.assert_array_equal(triplets["goal_k"], np.stack([e, k], 1).astype(np.float32))
    np.testing.assert_array_equal(triplets["state_i"][:, :2], np.stack([e, i], 1))
    np.testing.assert_array_equal(triplets["state_j"][:, :2], np.stack([e, j], 1))
    np.testing.assert_allclose(triplets["action_i"] * 1000, np.stack([e, i], 1), atol=1e-3)
    np.testing.assert_allclose(triplets["action_j"] * 1000, np.stack([e, j], 1), atol=1e-3)


# --------------------------------------------------------------------------------------------------
# 6. Temporary freezes (Algorithm 1 lines 11-16)
# --------------------------------------------------------------------------------------------------
def test_planner_step_under_freeze_moves_only_the_planner():
    """Backward + Adam step of Eq. (8) under frozen(critic, worker, decoder) leaves them bit-identical."""
    critic, worker, planner, decoder = random_networks(0)
    state, goal = torch.randn(64, 6), torch.randn(64, 3)
    before = {m: snapshot(m) for m in (critic, worker, planner, decoder)}
    optimiser = torch.optim.Adam(planner.parameters(), lr=1e-3)
    with mhrl.frozen(critic, worker, decoder):
        objective = mhrl.planner_objective(critic, worker, planner, decoder, state, goal, None, 2)
    (-objective.mean()).backward()
    optimiser.step()
    for m in (critic, worker, decoder):
        assert unchanged(m, before[m]) and all(p.grad is None for p in m.parameters())
        assert all(p.requires_grad for p in m.parameters())  # the freeze was only temporary
    assert all(p.grad is not None for p in planner.parameters())
    assert not unchanged(planner, before[planner])


def test_decoder_loss_sends_no_gradient_into_e2():
    """As in Agent.update, z_goal = e2(s, g) is computed without gradient, so L_D cannot move e2."""
    critic, _, _, decoder = random_networks(0)
    state, goal = torch.randn(64, 6), torch.randn(64, 3)
    with torch.no_grad():
        z_goal = critic.encode_goal(state, goal)
    mhrl.decoder_loss(decoder(z_goal), goal).backward()
    assert all(p.grad is None for p in critic.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in decoder.net[-1].parameters())


@pytest.mark.parametrize("agent, worker", [("hier", "small"), ("hier", "quadrants"), ("flat", "capable")])
def test_each_update_step_changes_only_its_own_network(monkeypatch, agent, worker):
    """In Agent.update the critic step moves only the critic, the decoder step only the decoder, the
    planner step only the planner, the worker step only the worker; targets move only in update_targets."""
    info = env_info(has_quadrants=True)
    hier = agent == "hier"
    s = tiny_settings(agent=agent, worker=worker)
    a = mhrl.Agent(s, info)
    names = ["critic", "worker", "planner", "decoder", "critic_target", "worker_target"]
    record = []
    original_step = a._step

    def watched_step(name, loss):
        before = {n: snapshot(getattr(a, n)) for n in names}
        original_step(name, loss)
        changed = {n for n in names if not unchanged(getattr(a, n), before[n])}
        record.append((name, changed))

    monkeypatch.setattr(a, "_step", watched_step)
    for seed in range(3):
        batch, triplets = synthetic_batch(info, 64, seed)
        a.update(batch, triplets if hier else None)
    expected_order = ["critic", "decoder", "planner", "worker"] if hier else ["critic", "worker"]
    assert [name for name, _ in record] == expected_order * 3
    for name, changed in record:
        assert changed == {name}, f"the {name} step changed {sorted(changed)}"
    before = {n: snapshot(getattr(a, n)) for n in names}
    a.update_targets()
    changed = {n for n in names if not unchanged(getattr(a, n), before[n])}
    assert changed == {"critic_target", "worker_target"}


def test_target_update_is_polyak_with_rho_on_the_target():
    """update_targets sets theta' <- rho theta' + (1 - rho) theta for critic and worker."""
    agent = mhrl.Agent(tiny_settings(rho=0.9), env_info())
    with torch.no_grad():
        for p in list(agent.critic.parameters()) + list(agent.worker.parameters()):
            p.add_(1.0)
    pairs = [(agent.critic, agent.critic_target), (agent.worker, agent.worker_target)]
    expected = [[0.9 * t + 0.1 * p for p, t in zip(net.parameters(), target.parameters())] for net, target in pairs]
    agent.update_targets()
    for (_, target), wanted in zip(pairs, expected):
        for t, w in zip(target.parameters(), wanted):
            torch.testing.assert_close(t, w, rtol=0, atol=1e-6)


# --------------------------------------------------------------------------------------------------
# 7. Quadrant ensemble (Sec. 5.4)
# --------------------------------------------------------------------------------------------------
def test_quadrant_of_numbers_the_four_sign_patterns_of_x_and_y():
    """quadrant_of gives 0..3 by the signs of (x, y) and ignores the other state entries."""
    states = np.array([[-1.0, -2.0, 9, 9], [1.0, -2.0, -9, 9], [-1.0, 2.0, 9, -9], [1.0, 2.0, -9, -9],
                       [0.0, 0.0, 0, 0]])
    np.testing.assert_array_equal(mhrl.quadrant_of(states), [0, 1, 2, 3, 3])


def test_quadrant_worker_routes_each_row_to_its_quadrants_expert_only():
    """Worker(experts=4): a row's action is tanh(expert[q](row)), and its loss reaches expert q only."""
    torch.manual_seed(0)
    worker = mhrl.Worker(4, 2, 2, [8], experts=4)
    raw = torch.randn(40, 4)
    state, goal = raw, torch.randn(40, 2)
    quadrant = torch.from_numpy(mhrl.quadrant_of(raw.numpy()))
    assert set(quadrant.tolist()) == {0, 1, 2, 3}
    action = worker(state, goal, quadrant)
    x = torch.cat([state, goal], -1)
    for row in range(40):
        expected = torch.tanh(worker.experts[int(quadrant[row])](x[row:row + 1]))[0]
        torch.testing.assert_close(action[row], expected, rtol=0, atol=1e-6)
    for row in range(8):
        worker.zero_grad(set_to_none=True)
        worker(state, goal, quadrant)[row].sum().backward()
        for q, expert in enumerate(worker.experts):
            reached = any(p.grad is not None and p.grad.abs().sum() > 0 for p in expert.parameters())
            assert reached == (q == int(quadrant[row])), f"row {row} (quadrant {quadrant[row]}) reached expert {q}"


def test_agent_routes_by_the_raw_position_not_the_normalised_one():
    """Agent.act picks the expert from the raw (x, y) sign even when normalisation flips the sign."""
    torch.manual_seed(0)
    a = mhrl.Agent(tiny_settings(agent="flat", worker="quadrants", reg=None), env_info(4, 2, 2, has_quadrants=True))
    a.state_norm.update(np.array([[5.0, 5.0, 0, 0], [7.0, 7.0, 1, 1]]))  # mean x, y = 6: signs flip
    raw_state = np.array([[1.0, 2.0, 0.3, 0.1], [-1.0, 3.0, 0.0, 0.2], [2.0, -1.0, 0.5, 0.5]], np.float32)
    raw_goal = np.zeros((3, 2), np.float32)
    action = a.act(raw_state, raw_goal)
    x = torch.cat([a.state_norm(raw_state), a.goal_norm(raw_goal)], -1)
    for row, q in enumerate(mhrl.quadrant_of(raw_state)):
        expected = torch.tanh(a.worker.experts[q](x[row:row + 1]))[0].detach().numpy()
        np.testing.assert_allclose(action[row], expected, atol=1e-6)


def test_td_target_takes_the_next_action_from_the_next_states_quadrant(monkeypatch):
    """In Agent.update the target worker acts on s' with the quadrant of s' (raw), the worker on s with s's."""
    info = env_info(4, 2, 2, has_quadrants=True)
    agent = mhrl.Agent(tiny_settings(agent="hier", worker="quadrants"), info)
    batch, triplets = synthetic_batch(info, 64, 0)
    batch["next_state"][:, :2] = -batch["state"][:, :2]  # every transition changes quadrant
    calls = {"worker": [], "worker_target": []}
    for name in calls:
        module = getattr(agent, name)
        def record(module, args, kwargs, name=name):
            calls[name].append((args[2] if len(args) > 2 else kwargs["quadrant"]).clone())
        module.register_forward_pre_hook(record, with_kwargs=True)
    agent.update(batch, triplets)
    np.testing.assert_array_equal(calls["worker_target"][0].numpy(), mhrl.quadrant_of(batch["next_state"]))
    for quadrant in calls["worker"]:  # Eq. (3) and every context of Eq. (8) are at s
        np.testing.assert_array_equal(quadrant.numpy(), mhrl.quadrant_of(batch["state"]))


@pytest.mark.parametrize("env_id", ["FetchPush-v4", "PointMaze_Medium_Diverse_GR-v3"])
def test_four_small_workers_have_fewer_parameters_than_one_capable_worker(env_id):
    """With the default sizes (8 vs 3 x 256), the quadrant ensemble is far smaller than the capable worker."""
    _, info = mhrl.probe_env(env_id)
    def count(worker):  # worker sizes are the Settings defaults; hidden only shrinks the critic here
        return sum(p.numel() for p in mhrl.Agent(mhrl.Settings(worker=worker, hidden=8), info).worker.parameters())

    small, quadrants, capable = count("small"), count("quadrants"), count("capable")
    assert quadrants == 4 * small
    assert quadrants < capable / 10, (quadrants, capable)


# --------------------------------------------------------------------------------------------------
# 8. Acting: Algorithm 3 with N = 1 is Algorithm 2
# --------------------------------------------------------------------------------------------------
def test_one_hop_action_selection_is_algorithm_2():
    """Agent.act with hops = 1 and no noise returns Algorithm 2's action, written out line by line.

    Agent.act clamps the decoded subgoal to +-clip_normalised (the range of the worker's training
    goals); the same clamp is applied below after line 7, and the decoder is scaled up so that the
    clamp binds on some rows (the test would miss it otherwise)."""
    info = env_info(6, 3, 2)
    torch.manual_seed(0)
    agent = mhrl.Agent(tiny_settings(agent="hier", hops=1), info)
    rng = np.random.default_rng(0)
    agent.state_norm.update(rng.normal(2.0, 3.0, (100, 6)))
    agent.goal_norm.update(rng.normal(-1.0, 0.5, (100, 3)))
    with torch.no_grad():
        agent.decoder.net[-1].weight.mul_(40.0)
    raw_state, raw_goal = rng.normal(2.0, 3.0, (200, 6)), rng.normal(-1.0, 0.5, (200, 3))
    critic, worker, planner, decoder = agent.critic, agent.worker, agent.planner, agent.decoder
    with torch.no_grad():
        s_t, g_final = agent.state_norm(raw_state), agent.goal_norm(raw_goal)
        z_goal = critic.e2(torch.cat([s_t, g_final], -1))  # line 3
        a_est = worker(s_t, g_final)  # line 4
        z1 = critic.e1(torch.cat([s_t, a_est], -1))  # line 5
        z_sub = planner(z1, z_goal)  # line 6
        g_sub = decoder(z_sub)  # line 7
        clip = agent.s.clip_normalised
        assert (g_sub.abs() > clip).any(dim=1).float().mean() > 0.1  # the clamp binds on many rows
        g_sub = g_sub.clamp(-clip, clip)
        a_t = worker(s_t, g_sub)  # line 8
    np.testing.assert_allclose(agent.act(raw_state, raw_goal), a_t.numpy(), rtol=0, atol=1e-6)


# --------------------------------------------------------------------------------------------------
# 9. End to end through main(): log, checkpoint, --eval, --resume, seeding
# --------------------------------------------------------------------------------------------------
REQUIRED_COLUMNS = ["epoch", "env_steps", "updates", "success_rate", "critic_loss", "worker_loss", "planner_loss",
                    "decoder_loss", "collect_seconds", "update_seconds", "eval_seconds", "wall_seconds"]


def numbers(rows):
    return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in rows]


@pytest.mark.parametrize("env_id, horizon", [("PointMaze_Medium_Diverse_GR-v3", 600), ("FetchPush-v4", 50)])
def test_main_logs_checkpoints_evaluates_and_resumes_exactly(tmp_path, capsys, env_id, horizon):
    """main writes the CSV and a weights_only checkpoint; --eval reloads it; 2 epochs in one go equal
    1 epoch + 1 resumed epoch (log and final networks); the same seed repeats, another seed does not."""
    run = lambda name, *extra: run_main(capsys, ["--env", env_id, *TINY, "--log", str(tmp_path / f"{name}.csv"),  # noqa: E731
                                                 "--save", str(tmp_path / f"{name}.pt"), *extra])
    assert run("whole", "--epochs", "2")[0] == 0
    rows = read_csv(tmp_path / "whole.csv")
    assert set(REQUIRED_COLUMNS) <= set(rows[0])
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    assert [int(r["env_steps"]) for r in rows] == [2 * 2 * horizon, 2 * 2 * 2 * horizon]  # cycles x episodes x T
    assert [int(r["updates"]) for r in rows] == [6, 12]
    assert all(0.0 <= float(r["success_rate"]) <= 1.0 for r in rows)
    assert all(np.isfinite(float(r[c])) for r in rows for c in REQUIRED_COLUMNS)
    state = torch.load(tmp_path / "whole.pt", weights_only=True)
    assert state["format"] == mhrl.CHECKPOINT_FORMAT and state["training"]["epoch"] == 2

    rc, out, err = run_main(capsys, ["--eval", str(tmp_path / "whole.pt"), "--eval-episodes", "2", "--threads", "1"])
    assert rc == 0, err
    match = re.search(r"success rate (\d\.\d+)", out)
    assert match and 0.0 <= float(match.group(1)) <= 1.0, out

    assert run("resumed", "--epochs", "1")[0] == 0
    rc, _, err = run_main(capsys, ["--resume", str(tmp_path / "resumed.pt"), "--epochs", "2", "--threads", "1"])
    assert rc == 0, err
    assert numbers(read_csv(tmp_path / "resumed.csv")) == numbers(rows)
    resumed = torch.load(tmp_path / "resumed.pt", weights_only=True)
    for net, params in state["agent"]["networks"].items():
        for key, value in params.items():
            assert torch.equal(value, resumed["agent"]["networks"][net][key]), f"{net}.{key}"

    assert run("again", "--epochs", "2")[0] == 0
    assert numbers(read_csv(tmp_path / "again.csv")) == numbers(rows)
    assert run("other_seed", "--epochs", "1", "--seed", "1")[0] == 0
    assert read_csv(tmp_path / "other_seed.csv")[0]["critic_loss"] != rows[0]["critic_loss"]


# --------------------------------------------------------------------------------------------------
# 10. Bad input: one line on stderr, exit code 2
# --------------------------------------------------------------------------------------------------
def write_plain_dict(path):
    torch.save({"weights": torch.zeros(3)}, path)


def write_text(path):
    path.write_text("not a checkpoint\n")


BAD_INPUTS = [
    (["--env", "NoSuchEnv-v0"], None, "unknown env"),
    (["--env", "CartPole-v1"], None, "not goal-conditioned"),
    (["--hops", "0"], None, "--hops"),
    (["--hops", "two"], None, "--hops"),
    (["--batch-size", "0"], None, "--batch-size"),
    (["--reg", "-1"], None, "--reg"),
    (["--eval", "{tmp}/missing.pt"], None, "does not exist"),
    (["--resume", "{tmp}/missing.pt"], None, "does not exist"),
    (["--eval", "{tmp}/plain.pt"], write_plain_dict, "not an mhrl checkpoint"),
    (["--eval", "{tmp}/text.pt"], write_text, "cannot read checkpoint"),
    (["--resume", "{tmp}/text.pt"], write_text, "cannot read checkpoint"),
    (["--env", "FetchPush-v4", "--worker", "quadrants"], None, "quadrants"),
]


@pytest.mark.parametrize("args, prepare, message", BAD_INPUTS, ids=[" ".join(a) for a, _, _ in BAD_INPUTS])
def test_bad_input_gives_one_line_error_and_exit_code_2(tmp_path, capsys, args, prepare, message):
    """Wrong input ends with 'mhrl.py: error: ...' on one line, exit code 2, no traceback."""
    if prepare is not None:
        prepare(tmp_path / os.path.basename(args[-1]))
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    rc, out, err = run_main(capsys, [*TINY, "--epochs", "1", *args])  # args last: they win
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mhrl.py: error: "), err
    assert message in lines[0] and "Traceback" not in err


def test_nan_loss_stops_the_run_with_a_message_and_keeps_the_finished_epochs(tmp_path, capsys, monkeypatch):
    """A loss that turns NaN in epoch 2 ends the run with exit code 1 and a one-line message; the log
    keeps epoch 1's row and the checkpoint stays at epoch 1."""
    real, calls = mhrl.trajectory_regulariser, []

    def regulariser_that_diverges(*args):
        calls.append(1)
        value = real(*args)
        return value * float("nan") if len(calls) > 6 else value  # 2 cycles x 3 updates = epoch 1

    monkeypatch.setattr(mhrl, "trajectory_regulariser", regulariser_that_diverges)
    log, checkpoint = tmp_path / "log.csv", tmp_path / "run.pt"
    rc, out, err = run_main(capsys, ["--env", "FetchPush-v4", *TINY, "--epochs", "3", "--log", str(log),
                                     "--save", str(checkpoint)])
    assert rc == 1
    assert "diverged" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert [int(r["epoch"]) for r in read_csv(log)] == [1]
    assert torch.load(checkpoint, weights_only=True)["training"]["epoch"] == 1


def test_mujoco_3_12_gives_one_line_error_for_fetch(capsys, monkeypatch):
    """With mujoco >= 3.12 (which breaks gymnasium-robotics 1.4.2's Fetch envs) FetchPush fails cleanly."""
    import mujoco
    monkeypatch.setattr(mujoco, "__version__", "3.12.0")
    rc, _, err = run_main(capsys, ["--env", "FetchPush-v4", *TINY, "--epochs", "1"])
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "mujoco 3.12.0" in lines[0] and "mujoco<3.12" in lines[0], err


# --------------------------------------------------------------------------------------------------
# 11. The agent learns
# --------------------------------------------------------------------------------------------------
# A flat MRN DDPG+HER agent (the critic, worker, HER, normalisers, collection and evaluation the
# hierarchy is built on) on the small U maze, 300 steps per episode. Checked on this machine: with
# zero action 0 of 200 episodes succeed; this run's last-epoch success over 20 episodes was 0.60,
# 0.80, 0.70 for seeds 0, 1, 2 (about 25 s each on one core), and 0.00 / 0.05 / 0.00 per epoch with
# --lr 1e-7 (learning broken), so the test fails when the agent does not learn. --rho 0.2 (instead of
# 0.9) matters at this tiny budget: with 0.9 the same run is still near 0.1 after 30000 steps. The
# hierarchical agent also learns here (0.35 after 3 epochs with --hops 1 --hidden 32) but is two to
# three times slower per update, too slow for this suite.
LEARNING_RUN = ["--env", "PointMaze_UMaze-v3", "--agent", "flat", "--worker", "capable", "--hidden", "64",
                "--capable-hidden", "64", "--epochs", "3", "--cycles", "20", "--episodes", "1", "--updates", "40",
                "--batch-size", "256", "--rho", "0.2", "--eval-episodes", "20", "--threads", "1", "--seed", "1"]


def test_agent_learns_to_reach_goals_in_a_small_maze(tmp_path, capsys):
    """18000 env steps on PointMaze_UMaze-v3 take the success rate from chance (0%) to at least 40%."""
    rc, _, err = run_main(capsys, [*LEARNING_RUN, "--log", str(tmp_path / "learn.csv")])
    assert rc == 0, err
    success = [float(row["success_rate"]) for row in read_csv(tmp_path / "learn.csv")]
    assert success[-1] >= 0.4, f"success rate per epoch {success}: the agent did not learn"


# --------------------------------------------------------------------------------------------------
# 12. tutorial.md quotes mhrl.py exactly
# --------------------------------------------------------------------------------------------------
def python_blocks(markdown: str) -> list[tuple[int, str]]:
    """(line number, text) of every ```python fenced block, indented ones (in list items) included."""
    pattern = re.compile(r"^[ \t]*```python[ \t]*\n(.*?)^[ \t]*```", flags=re.S | re.M)
    return [(markdown.count("\n", 0, m.start()) + 1, m.group(1)) for m in pattern.finditer(markdown)]


def test_every_python_block_of_the_tutorial_is_quoted_from_mhrl():
    """Every ```python block of tutorial.md appears in mhrl.py (whitespace ignored): no drift."""
    path = os.path.join(HERE, "tutorial.md")
    assert os.path.isfile(path), "tutorial.md is missing: it is part of the product and must quote mhrl.py"
    with open(path) as f:
        blocks = python_blocks(f.read())
    with open(os.path.join(HERE, "mhrl.py")) as f:
        source = re.sub(r"\s+", "", f.read())
    assert blocks, "tutorial.md has no ```python blocks quoting mhrl.py"
    drifted = [(line, text) for line, text in blocks if re.sub(r"\s+", "", text) not in source]
    report = "\n".join(f"  tutorial.md:{line}: {text.strip().splitlines()[0] if text.strip() else '(empty)'}"
                       for line, text in drifted)
    assert not drifted, f"{len(drifted)} of {len(blocks)} python blocks are not in mhrl.py:\n{report}"
