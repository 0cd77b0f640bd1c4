"""Tests of mhrl.py: each checks one property the paper (or the authors' runs) states.

Part I, the maths, follows the paper: the networks and the MRN axioms (Sec. 3.4), Eqs. (1), (2),
(3), (4), (8), (9) and (10), Algorithm 1, Algorithms 2 and 3, and the quadrant ensemble (Sec. 5.4).
Its tests are marked `maths`: they build networks and agents, and at most run Agent.update, never a
training run through main() or Trainer.train. They take about fifteen seconds on two cores:

    python -m pytest -m maths -q

Part II, the plumbing: runs, files, interrupts, precision, presets, the command line and bad input,
the tutorial's quotes, and the one learning run. `python -m pytest test_mhrl.py` runs both parts (a
few minutes on two cores). Tiny networks everywhere except where a default size is the point.

Every Agent here comes from `make_agent`; the runs through main() use one schedule, `TINY`, except
the learning run (`LEARNING_RUN`).
"""
import copy
import csv
import dataclasses
import hashlib
import io
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

import mhrl

torch.set_num_threads(1)

HERE = os.path.dirname(os.path.abspath(__file__))

# The mark of every test of Part I (registered in pytest.ini): `pytest -m maths` runs the maths alone.
maths = pytest.mark.maths


# ==================================================================================================
# Helpers: the one way to build an agent, made-up data, the maths written out by hand
# ==================================================================================================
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


# Values that keep a wrong line visible where a default would hide it: gamma = 0.8, so that the TD
# clamp at -1/(1-gamma) = -5 binds on some rows; lambda = 0.37 and an action penalty of 0.3, not 1.
REVEALING = dict(gamma=0.8, reg=0.37, action_penalty=0.3, batch_size=16)


def make_agent(seed=0, info=None, *, settings=None, fitted=False, distinct_targets=False, **overrides) -> mhrl.Agent:
    """The one way this file builds an Agent: torch seeded with `seed`, then mhrl.Agent(settings, info).

    settings: tiny_settings with REVEALING unless given (a test of default sizes passes mhrl.Settings);
    overrides change either. info: env_info(has_quadrants=True) unless given. fitted: the normalisers
    are fitted to random data (mean and std far from 0 and 1), so that a test can tell which
    normaliser, if any, an input went through. distinct_targets: the target nets are moved away from
    the online ones, so that a test can tell which net a computation used."""
    info = info or env_info(has_quadrants=True)
    if settings is None:
        settings = tiny_settings(**{**REVEALING, **overrides})
    else:
        settings = dataclasses.replace(settings, **overrides)
    torch.manual_seed(seed)
    agent = mhrl.Agent(settings, info)
    if fitted:
        rng = np.random.default_rng(seed)
        agent.state_norm.update(rng.normal(0.5, 2.0, (200, info.state_dim)))
        agent.goal_norm.update(rng.normal(-0.3, 0.7, (200, info.goal_dim)))
    if distinct_targets:
        with torch.no_grad():
            for target in (agent.critic_target, agent.worker_target):
                for p in target.parameters():
                    p.add_(0.3 * torch.randn_like(p))
    return agent


def networks(agent: mhrl.Agent):
    """(critic, worker, planner, decoder): the tests of one function of the maths take them from an agent."""
    return agent.critic, agent.worker, agent.planner, agent.decoder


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


def snapshot(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def unchanged(module: torch.nn.Module, before: list[torch.Tensor]) -> bool:
    return all(torch.equal(p, q) for p, q in zip(module.parameters(), before))


def layer_types(net):
    return [type(m).__name__ for m in net]


# --- The maths written out, for the tests of Part I to compare with ------------------------------
# Each is written from the equation with the networks' parts (e1, e2, phi, h, f), never through the
# function under test; the worker, planner and decoder modules are called as they are, each being
# checked on its own in Part I.
def hand_distance(critic, z_a, z_b):
    """d(z_a, z_b) from the critic's parts: Sec. 3.4 for MRN, Eq. (10) for the concat critic."""
    if isinstance(critic, mhrl.MRNCritic):
        d_sym = ((critic.phi(z_a) - critic.phi(z_b)) ** 2).sum(-1).sqrt()
        d_asym = (critic.h(z_a) - critic.h(z_b)).clamp(min=0.0).max(-1).values
        return d_sym + d_asym
    return torch.nn.functional.softplus(critic.f(torch.cat([z_a, z_b], -1))).squeeze(-1)


def hand_q(critic, state, action, goal):
    """Q(s, a, g) = -d(e1([s, a]), e2([s, g]))."""
    return -hand_distance(critic, critic.e1(torch.cat([state, action], -1)), critic.e2(torch.cat([state, goal], -1)))


def hand_eq_8(critic, worker, planner, decoder, state, goal, quadrant, hops, first_context=None):
    """J of Eq. (8), written from App. A: z_w^(0) = e2(s, g); hop i: z_w^(i) = pi_hl(z1, z_w^(i-1)), its
    context z1 = e1(s, pi_ll(s, aim)) with aim = g at the first hop and D(z_w^(i-1)) after;
    J = sum_i Q(z_w^(i), z_w^(i-1)) + Q(z1', z_w^(N)), z1' = e1(s, pi_ll(s, D(z_w^(N))))."""
    z_previous = critic.e2(torch.cat([state, goal], -1))
    z1 = first_context
    if z1 is None:
        z1 = critic.e1(torch.cat([state, worker(state, goal, quadrant)], -1))
    legs = []
    for hop in range(hops):
        z_next = planner(z1, z_previous)
        legs.append(-hand_distance(critic, z_next, z_previous))
        z1 = critic.e1(torch.cat([state, worker(state, decoder(z_next), quadrant)], -1))
        z_previous = z_next
    return sum(legs) - hand_distance(critic, z1, z_previous)


def direct_value(critic, worker, planner, decoder, state, goal, hops, quadrant=None, first_context=None):
    """Q(z1, z_w^(0)) with z1 = e1(s, pi_ll(s, D(z_w^(N)))), the context planner_objective ends with."""
    waypoints, subgoal = mhrl.refine_waypoints(critic, worker, planner, decoder, state, goal, hops, quadrant,
                                               first_context=first_context)
    z1_final = critic.encode_state_action(state, worker(state, subgoal, quadrant))
    return -critic.latent_distance(z1_final, waypoints[0])


def agent_twin(agent):
    """A copy of the agent (networks, normalisers, optimisers), taken before an optimiser step: not a
    new build, the same settings, weights and statistics."""
    return copy.deepcopy(agent)


def recorded_update(agent, batch, triplets):
    """agent.update(batch, triplets), recording for each optimiser step: a twin of the agent as it was
    just before the step, the loss, the gradient the step left on each of its network's parameters, and
    the critic's gradient after the step."""
    steps, original_step = {}, agent._step

    def gradients(module):
        return [torch.zeros_like(p) if p.grad is None else p.grad.clone() for p in module.parameters()]

    def recording_step(name, loss):
        twin = agent_twin(agent)
        original_step(name, loss)
        steps[name] = (twin, loss.detach().clone(), gradients(getattr(agent, name)), gradients(agent.critic))

    agent._step = recording_step
    try:
        agent.update(batch, triplets)
    finally:
        del agent._step
    return steps


def assert_gradient_of(loss, module, recorded, what):
    """The recorded gradient equals d loss / d (module's parameters), as one vector, to 1e-4 relative."""
    expected = torch.cat([g.flatten() for g in torch.autograd.grad(loss, list(module.parameters()),
                                                                   allow_unused=True, materialize_grads=True)])
    got = torch.cat([g.flatten() for g in recorded])
    error = (got - expected).norm().item()
    assert expected.norm().item() > 0, f"{what}: zero expected gradient, the test would be vacuous"
    assert error <= 1e-4 * expected.norm().item() + 1e-7, \
        f"{what}: gradient differs by {error:.3g} (norm {expected.norm().item():.3g})"


def inputs_of(agent, batch):
    """The normalised minibatch as Agent.update should see it (the normalisers have tests of their own)."""
    return (agent.state_norm(batch["state"]), agent.state_norm(batch["next_state"]), agent.goal_norm(batch["goal"]),
            torch.from_numpy(batch["action"]), torch.from_numpy(batch["reward"]))


def quadrants_of(agent, raw_state):
    return torch.from_numpy(mhrl.quadrant_of(raw_state)) if agent.s.worker == "quadrants" else None


# ##################################################################################################
# PART I. THE MATHS, in the paper's order. Every test is @maths: none trains through main().
# ##################################################################################################
# Each test pins one piece of the method's maths to a value computed independently: by hand on tiny
# inputs, or written out from the equation (the hand_* helpers above). The update tests run one
# Agent.update and compare each optimiser step's gradient (recorded through Agent._step) with the
# gradient of the loss written out from its equation, on the networks as they were just before that
# step. The settings avoid values that would hide a wrong line: lambda = 0.37 (not 1), REVEALING's
# gamma and action penalty, fitted normalisers (not identity), and target nets that differ from the
# online ones (make_agent's fitted and distinct_targets).

# ==================================================================================================
# Sec. 3.4: the networks, and the MRN critic's d = d_sym + d_asym, a quasipseudometric for any weights
# ==================================================================================================
@maths
def test_every_network_has_the_layer_pattern_and_sizes_of_the_authors_runs():
    """Hidden layers are Linear -> LayerNorm -> ReLU; e1, e2 and the planner end with LayerNorm + ReLU
    (non-negative latents in one space); phi, h, the decoder and the worker end with a Linear layer."""
    block = ["Linear", "LayerNorm", "ReLU"]
    assert layer_types(mhrl.mlp([3, 4, 5])) == block + ["Linear"]
    assert layer_types(mhrl.mlp([3, 4, 5, 6], end_with_layer_norm_relu=True)) == block * 3
    S, G, A = 6, 3, 2
    agent = make_agent(info=env_info(S, G, A))
    critic, H = agent.critic, agent.s.hidden
    for net, n_in in [(critic.e1, S + A), (critic.e2, S + G), (agent.planner.net, 2 * H)]:
        assert layer_types(net) == block * 2 and net[0].in_features == n_in and net[-3].out_features == H
    for net, n_out in [(critic.phi, agent.s.metric_dim), (critic.h, agent.s.asym_heads), (agent.decoder.net, G),
                       (agent.worker.experts[0], A)]:
        assert layer_types(net) == block + ["Linear"] and net[-1].out_features == n_out


@maths
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_mrn_distance_is_nonnegative_zero_on_diagonal_and_satisfies_triangle_inequality(seed):
    """d >= 0, d(z, z) = 0 and d(a, c) <= d(a, b) + d(b, c) for random latents and random weights."""
    critic = make_agent(seed).critic  # latents of 32, 8 metric dimensions and 8 asymmetric heads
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


@maths
def test_mrn_distance_can_be_asymmetric_and_only_through_its_asymmetric_heads():
    """d(a, b) != d(b, a) for a concrete pair; the symmetric part phi is symmetric, the gap is h's."""
    critic = make_agent(0).critic
    with torch.no_grad():
        a, b = torch.randn(1, 32).relu(), torch.randn(1, 32).relu()
        (phi_a, h_a), (phi_b, h_b) = critic.heads(a), critic.heads(b)
        d_ab, d_ba = critic.latent_distance(a, b).item(), critic.latent_distance(b, a).item()
        sym = torch.linalg.vector_norm(phi_a - phi_b).item()
        asym_ab, asym_ba = (h_a - h_b).relu().max().item(), (h_b - h_a).relu().max().item()
    assert abs(d_ab - d_ba) > 1e-3, (d_ab, d_ba)
    assert d_ab == pytest.approx(sym + asym_ab, rel=1e-6) and d_ba == pytest.approx(sym + asym_ba, rel=1e-6)
    assert d_ab - d_ba == pytest.approx(asym_ab - asym_ba, abs=1e-5)


# ==================================================================================================
# Eq. (1): Q(s, a, g) = -d(e1(s, a), e2(s, g)); the one-hop planner objective J = Q(z1, z_sub) + Q(z_sub, z2)
# ==================================================================================================
@maths
@pytest.mark.parametrize("kind", ["mrn", "concat"])
def test_critic_q_is_minus_the_distance_from_e1_of_state_action_to_e2_of_state_goal(kind):
    """Q(s, a, g) = -d(e1([s, a]), e2([s, g])) with d from Sec. 3.4 (MRN) or Eq. (10) (concat); Q < 0,
    and the direction matters: d(z1, z2) != d(z2, z1) on these nets, so swapped arguments would show."""
    critic = make_agent(0, critic=kind).critic
    state, action, goal = torch.randn(64, 6), torch.rand(64, 2) * 2 - 1, torch.randn(64, 3)
    with torch.no_grad():
        q = critic(state, action, goal)
        torch.testing.assert_close(q, hand_q(critic, state, action, goal), rtol=1e-5, atol=1e-6)
        z1, z2 = critic.e1(torch.cat([state, action], -1)), critic.e2(torch.cat([state, goal], -1))
        torch.testing.assert_close(critic.latent_distance(z1, z2), hand_distance(critic, z1, z2), rtol=1e-5, atol=1e-6)
        assert (hand_distance(critic, z2, z1) + q).abs().max() > 1e-3
    assert (q < 0).all()


@maths
def test_one_hop_planner_objective_is_eq_1_with_its_context_re_estimated_at_the_subgoal():
    """hops = 1: planner_objective = Q(z1', z_sub) + Q(z_sub, z2), Eq. (1) written out: z2 = e2(s, g),
    z_sub = pi_hl(z1, z2) planned from z1 = e1(s, pi_ll(s, g)) (Algorithm 2, lines 3-6), and the first
    term's context z1' = e1(s, pi_ll(s, D(z_sub))) re-estimated with the worker aimed at the decoded
    subgoal (App. A.2); with a given first context (and z_goal, goal_heads), z_sub is planned from it."""
    critic, worker, planner, decoder = networks(make_agent(1))
    state, goal = torch.randn(32, 6), torch.randn(32, 3)

    def e1(action):
        return critic.e1(torch.cat([state, action], -1))

    def eq_1(z_sub):
        return -hand_distance(critic, e1(worker(state, decoder(z_sub))), z_sub) - hand_distance(critic, z_sub, z2)
    with torch.no_grad():
        z2 = critic.e2(torch.cat([state, goal], -1))
        got = mhrl.planner_objective(critic, worker, planner, decoder, state, goal, 1)
        torch.testing.assert_close(got, eq_1(planner(e1(worker(state, goal)), z2)), rtol=1e-5, atol=1e-5)
        context = torch.randn(32, 32).relu()
        got = mhrl.planner_objective(critic, worker, planner, decoder, state, goal, 1, None, z_goal=z2,
                                     first_context=context, goal_heads=critic.heads(z2))
        torch.testing.assert_close(got, eq_1(planner(context, z2)), rtol=1e-5, atol=1e-5)


# ==================================================================================================
# Eq. (2): L_critic = L_TD + lambda L_Delta; the TD target; the triplets of L_Delta
# ==================================================================================================
@maths
def test_td_target_is_reward_plus_gamma_next_q_clipped_to_the_return_range():
    """y = clip(r + gamma Q', -1/(1-gamma), 0); with gamma = 0.5 the range is [-2, 0]."""
    reward = torch.tensor([-1.0, 0.0, -1.0, 0.0, 0.0, -1.0])
    next_q = torch.tensor([-0.4, -1.0, -3.0, -5.0, 1.0, 0.0])
    expected = torch.tensor([-1.2, -0.5, -2.0, -2.0, 0.0, -1.0])  # -2.5, -2.5 clipped up; 0.5 clipped down
    torch.testing.assert_close(mhrl.td_target(reward, next_q, 0.5), expected)


@maths
def test_trajectory_regulariser_is_zero_when_q_is_additive_along_the_path():
    """L_Delta = 0 when q_ij + q_jk == q_ik for every triplet, whatever the spans."""
    q_ij, q_jk = -torch.tensor([1.0, 2.5, 0.0, 7.0]), -torch.tensor([3.0, 0.5, 4.0, 2.0])
    span = torch.tensor([2.0, 3.0, 10.0, 48.0])
    assert mhrl.trajectory_regulariser(q_ij, q_jk, q_ij + q_jk, span).item() == 0.0


@maths
def test_trajectory_regulariser_matches_hand_computation_with_squared_span_denominator():
    """L_Delta = mean((q_ij + q_jk - q_ik)^2 / (k - i)^2), checked on three triplets by hand."""
    q_ij, q_jk, q_ik = torch.tensor([-1.0, -2.0, -4.0]), torch.tensor([-3.0, -1.0, -4.0]), torch.tensor([-3.0, -5.0, -5.0])
    span = torch.tensor([2.0, 5.0, 3.0])
    # residuals -1, 2, -3 -> 1/4, 4/25, 9/9 -> mean (0.25 + 0.16 + 1) / 3
    assert mhrl.trajectory_regulariser(q_ij, q_jk, q_ik, span).item() == pytest.approx((0.25 + 0.16 + 1.0) / 3)


@maths
def test_critic_loss_is_the_td_mean_squared_error_plus_lambda_times_the_regulariser():
    """Eq. (2): L_critic = mean (Q - y)^2 + lambda L_Delta, by hand."""
    q, target = torch.tensor([-1.0, -2.0]), torch.tensor([-1.5, -1.0])
    # ((-1 + 1.5)^2 + (-2 + 1)^2) / 2 = 0.625, plus 0.25 * 2
    assert mhrl.critic_loss(q, target, torch.tensor(2.0), 0.25).item() == pytest.approx(0.625 + 0.5)


@maths
def test_lambda_is_one_for_the_hierarchy_and_zero_for_the_flat_baseline_unless_given():
    """The paper sets lambda = 1 for "Hierarchy + Regularization"; the flat MRN baseline has none; --reg wins."""
    assert mhrl.Settings(agent="hier").lam == 1.0 and mhrl.Settings(agent="flat").lam == 0.0
    assert mhrl.Settings(agent="hier", reg=0.25).lam == 0.25 and mhrl.Settings(agent="hier", reg=0.0).lam == 0.0


@maths
def test_triplets_are_ordered_time_steps_of_one_episode_with_its_achieved_goals():
    """i < j < k <= T - 1 in one episode, span = k - i, goals = achieved goals at j and k of that episode."""
    n, T = 7, 50
    episodes = coded_episodes(n, T, 4, 2, 2, spacing=1.0)
    triplets = mhrl.sample_triplets(episodes, n, 20000, np.random.default_rng(0))
    e, i, j, k = triplets["episode"], triplets["i"], triplets["j"], triplets["k"]
    assert ((0 <= i) & (i < j) & (j < k) & (k <= T - 1)).all()
    np.testing.assert_array_equal(triplets["span"], (k - i).astype(np.float32))
    assert set(np.unique(k - i)) == set(range(2, T))  # every span in {2, ..., T-1}
    # Every episode; for a span L every start i in [0, T - L) and every j - i in 1..L-1 is drawn.
    assert set(np.unique(e)) == set(range(n))
    assert set(np.unique(i[k - i == 40])) == set(range(T - 40))
    assert set(np.unique(j[k - i == 5] - i[k - i == 5])) == {1, 2, 3, 4}
    np.testing.assert_array_equal(triplets["goal_j"], np.stack([e, j], 1).astype(np.float32))
    np.testing.assert_array_equal(triplets["goal_k"], np.stack([e, k], 1).astype(np.float32))
    np.testing.assert_array_equal(triplets["state_i"][:, :2], np.stack([e, i], 1))
    np.testing.assert_array_equal(triplets["state_j"][:, :2], np.stack([e, j], 1))
    np.testing.assert_allclose(triplets["action_i"] * 1000, np.stack([e, i], 1), atol=1e-3)
    np.testing.assert_allclose(triplets["action_j"] * 1000, np.stack([e, j], 1), atol=1e-3)


# (agent, worker, lambda, target scale): scale 1 puts some target values below the clip at -5, scale
# 0.05 (the target critic's distances shrunk 20 times) puts them all in (-1, 0), near the clip's top.
CRITIC_CASES = [("hier", "small", 0.37, 1.0), ("hier", "quadrants", 0.37, 1.0), ("flat", "small", 0.0, 1.0),
                ("hier", "small", 0.37, 0.05)]


@maths
@pytest.mark.parametrize("agent_kind, worker, lam, target_scale", CRITIC_CASES)
def test_critic_step_descends_eq_2_with_target_nets_clipped_targets_and_lambda(agent_kind, worker, lam, target_scale):
    """The critic's gradient is that of mean (Q - y)^2 + lambda L_Delta, written out: y = clip(r + gamma
    Q_target(s', pi_target(s', g), g), -1/(1-gamma), 0) with both target nets; L_Delta = mean (Q(s_i, a_i,
    g_j) + Q(s_j, a_j, g_k) - clip(Q_target(s_i, a_i, g_k)))^2 / span^2, g_j, g_k the triplet's achieved goals."""
    info = env_info(has_quadrants=True)
    agent = make_agent(0, info, fitted=True, distinct_targets=True, agent=agent_kind, worker=worker, reg=lam)
    with torch.no_grad():  # scaling the last layers of phi and h scales every target distance
        for layer in (agent.critic_target.phi[-1], agent.critic_target.h[-1]):
            layer.weight.mul_(target_scale)
            layer.bias.mul_(target_scale)
    batch, triplets = synthetic_batch(info, 16, 0)
    triplets = triplets if lam > 0 else None
    steps = recorded_update(agent, batch, triplets)
    twin, loss, grads, _ = steps["critic"]
    state, next_state, goal, action, reward = inputs_of(twin, batch)
    low = -1.0 / (1.0 - twin.s.gamma)
    with torch.no_grad():
        next_action = twin.worker_target(next_state, goal, quadrants_of(twin, batch["next_state"]))
        unclipped = reward + twin.s.gamma * hand_q(twin.critic_target, next_state, next_action, goal)
        if target_scale == 1.0:
            assert (unclipped < low).any() and (unclipped > low).any()  # the clamp binds on some rows only
        y = unclipped.clamp(low, 0.0)
    expected = ((hand_q(twin.critic, state, action, goal) - y) ** 2).mean()
    if triplets is not None:
        state_i, state_j = twin.state_norm(triplets["state_i"]), twin.state_norm(triplets["state_j"])
        action_i, action_j = torch.from_numpy(triplets["action_i"]), torch.from_numpy(triplets["action_j"])
        goal_j, goal_k = twin.goal_norm(triplets["goal_j"]), twin.goal_norm(triplets["goal_k"])
        with torch.no_grad():
            q_ik = hand_q(twin.critic_target, state_i, action_i, goal_k)
            if target_scale == 1.0:
                assert (q_ik < low).any() and (q_ik > low).any()
            else:
                assert (q_ik > -1.0).all()
            q_ik = q_ik.clamp(low, 0.0)
        q_ij, q_jk = hand_q(twin.critic, state_i, action_i, goal_j), hand_q(twin.critic, state_j, action_j, goal_k)
        residual = q_ij + q_jk - q_ik
        expected = expected + lam * (residual ** 2 / torch.from_numpy(triplets["span"]) ** 2).mean()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)
    assert_gradient_of(expected, twin.critic, grads, "critic")


# ==================================================================================================
# Eq. (3): the worker pi_ll and its loss L_ll = -E Q(s, pi_ll(s, g), g), on HER goals
# ==================================================================================================
@maths
def test_worker_is_tanh_of_an_mlp_on_state_then_goal():
    """pi_ll(s, g) = tanh(MLP([s, g])), so actions lie in (-1, 1) in units of the max action."""
    worker = make_agent(0).worker  # the small worker: one hidden layer of 8
    with torch.no_grad():
        worker.experts[0][-1].weight.mul_(10.0)  # pre-activations beyond +-1, where tanh differs from a clip
        state, goal = torch.randn(64, 6), torch.randn(64, 3)
        pre_activation = worker.experts[0](torch.cat([state, goal], -1))
        assert (pre_activation.abs() > 1.5).any()
        torch.testing.assert_close(worker(state, goal), torch.tanh(pre_activation), rtol=0, atol=1e-6)


@maths
def test_worker_loss_is_minus_the_mean_q_plus_the_action_penalty():
    """Eq. (3) with the authors' penalty: L_ll = -mean Q + c mean(a^2) over rows and action coordinates."""
    q_policy, action = torch.tensor([-1.0, -3.0]), torch.tensor([[0.5, -1.0], [0.0, 0.5]])
    # 2 + 0.3 * (0.25 + 1 + 0 + 0.25) / 4
    assert mhrl.worker_loss(q_policy, action, 0.3).item() == pytest.approx(2.0 + 0.3 * 0.375)


@maths
@pytest.mark.parametrize("env_id, shift", [("FetchPush-v4", 0.0), ("PointMaze_Medium_Diverse_GR-v3", -1.0)])
def test_her_relabels_with_later_achieved_goals_of_the_same_episode_and_env_rewards(env_id, shift):
    """HER goals come from t' in t+1..T of the same episode, with probability ~relabel_prob, and the
    reward is the env's compute_reward of (achieved goal at t+1, goal), shifted to {-1, 0}."""
    trainer = mhrl.Trainer(tiny_settings(env=env_id))  # for its env's info and reward_fn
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
    # Every stored episode and every time step t in 0..T-1 is drawn.
    assert set(np.unique(episode)) == set(range(n)) and set(np.unique(t)) == set(range(T))
    relabelled = goal[:, 1] > -50
    assert abs(relabelled.mean() - 0.8) < 0.03
    # Relabelled goals: an achieved goal of the same episode, from a later step t' in t+1..T.
    np.testing.assert_array_equal(goal[:, 0], episode)
    future_t = np.rint(goal[relabelled, 1] / spacing).astype(int)
    np.testing.assert_allclose(goal[relabelled, 1], spacing * future_t, atol=1e-5)
    t_relabelled = t[relabelled]
    assert (future_t >= t_relabelled + 1).all() and (future_t <= T).all()
    assert (future_t == T).any() and (future_t == t_relabelled + 1).any()  # both ends are drawn
    for step in range(T):  # and from every t, every t' in t+1..T (T included, not only from t = T-1)
        assert set(np.unique(future_t[t_relabelled == step])) == set(range(step + 1, T + 1)), f"t = {step}"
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
    trainer.close()


@maths
@pytest.mark.parametrize("agent_kind, worker", [("hier", "small"), ("hier", "quadrants"), ("flat", "small")])
def test_worker_step_descends_eq_3_on_her_goals_plus_the_action_penalty(agent_kind, worker):
    """The worker's gradient is that of -mean Q(s, pi_ll(s, g), g) + 0.3 mean pi_ll(s, g)^2 on the
    minibatch's HER goals, with the critic as updated just before."""
    info = env_info(has_quadrants=True)
    agent = make_agent(0, info, fitted=True, distinct_targets=True, agent=agent_kind, worker=worker,
                       reg=0.37 if agent_kind == "hier" else 0.0)
    batch, triplets = synthetic_batch(info, 16, 3)
    steps = recorded_update(agent, batch, triplets if agent_kind == "hier" else None)
    twin, loss, grads, _ = steps["worker"]
    state, _, goal, _, _ = inputs_of(twin, batch)
    policy_action = twin.worker(state, goal, quadrants_of(twin, batch["state"]))
    expected = -hand_q(twin.critic, state, policy_action, goal).mean() + 0.3 * (policy_action ** 2).mean()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)
    assert_gradient_of(expected, twin.worker, grads, "worker")


# ==================================================================================================
# Eq. (4): the decoder, L_D = E || g - D(e2(s, g)) ||^2 with e2 frozen
# ==================================================================================================
@maths
def test_decoder_loss_is_the_squared_error_averaged_over_rows_and_goal_coordinates():
    """Eq. (4): L_D = mean (D(z) - g)^2, by hand (the mean over goal coordinates, not their sum)."""
    decoded, goal = torch.tensor([[1.0, 2.0], [0.0, 0.0]]), torch.tensor([[0.0, 0.0], [1.0, -1.0]])
    assert mhrl.decoder_loss(decoded, goal).item() == pytest.approx((1 + 4 + 1 + 1) / 4)


@maths
def test_decoder_step_regresses_the_normalised_goal_from_detached_e2():
    """The decoder's gradient is that of mean (D(e2(s, g)) - g)^2 with g normalised and e2 (of the critic
    as updated just before) detached; its loss sends no gradient into the critic."""
    info = env_info()
    agent = make_agent(0, info, fitted=True, distinct_targets=True)
    batch, triplets = synthetic_batch(info, 16, 1)
    steps = recorded_update(agent, batch, triplets)
    twin, loss, grads, critic_grads = steps["decoder"]
    state, _, goal, _, _ = inputs_of(twin, batch)
    with torch.no_grad():
        z_goal = twin.critic.e2(torch.cat([state, goal], -1))
    expected = ((twin.decoder(z_goal) - goal) ** 2).mean()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)
    assert_gradient_of(expected, twin.decoder, grads, "decoder")
    for before, after in zip(steps["critic"][3], critic_grads):  # the critic's gradient is still its own loss's
        assert torch.equal(before, after)


# ==================================================================================================
# Eq. (8): the N-hop objective J = Q(z1, z_w^(N)) + sum_i Q(z_w^(i), z_w^(i-1)), and the planner step
# ==================================================================================================
@maths
@pytest.mark.parametrize("hops", [2, 3])  # hops = 1 is Eq. (1), tested written out in its own section
def test_planner_objective_is_eq_8_leg_by_leg(hops):
    """planner_objective = sum_i Q(z_w^(i), z_w^(i-1)) + Q(z1', z_w^(N)), each hop's context aimed at
    the previous waypoint (the final goal for the first), z1' aimed at the decoded last waypoint;
    with a given first context, the first hop uses it."""
    critic, worker, planner, decoder = networks(make_agent(1))
    state, goal = torch.randn(32, 6), torch.randn(32, 3)
    with torch.no_grad():
        got = mhrl.planner_objective(critic, worker, planner, decoder, state, goal, hops)
        torch.testing.assert_close(got, hand_eq_8(critic, worker, planner, decoder, state, goal, None, hops),
                                   rtol=1e-5, atol=1e-5)
        context = torch.randn(32, 32).relu()
        z_goal = critic.encode_goal(state, goal)
        got = mhrl.planner_objective(critic, worker, planner, decoder, state, goal, hops, None, z_goal=z_goal,
                                     first_context=context, goal_heads=critic.heads(z_goal))
        torch.testing.assert_close(got, hand_eq_8(critic, worker, planner, decoder, state, goal, None, hops, context),
                                   rtol=1e-5, atol=1e-5)


@maths
@pytest.mark.parametrize("hops", [1, 2, 3])
def test_planner_step_ascends_eq_8_through_the_frozen_worker_and_decoder(hops):
    """The planner's loss is -mean J with J of Eq. (8) (hand_eq_8) on the critic and decoder as updated
    just before and the worker before its own update, the first context e1(s, pi_ll(s, g)); its gradient
    reaches the planner through the later contexts' worker and decoder."""
    info = env_info()
    agent = make_agent(0, info, fitted=True, distinct_targets=True, hops=hops)
    batch, triplets = synthetic_batch(info, 16, 2)
    steps = recorded_update(agent, batch, triplets)
    twin, loss, grads, _ = steps["planner"]
    state, _, goal, _, _ = inputs_of(twin, batch)
    expected = -hand_eq_8(twin.critic, twin.worker, twin.planner, twin.decoder, state, goal, None, hops).mean()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)
    assert_gradient_of(expected, twin.planner, grads, "planner")


# ==================================================================================================
# Eq. (9): Q(z_i, z_j) + Q(z_j, z_k) <= Q(z_i, z_k), so J <= Q(z1, z_g); the bound_gap diagnostic
# ==================================================================================================
@maths
@pytest.mark.parametrize("hops", [1, 2, 4])
def test_n_hop_objective_never_exceeds_direct_q(hops):
    """planner_objective <= Q(z1_final, z_w^(0)) for random nets, before and after training the planner."""
    for seed in range(3):
        critic, worker, planner, decoder = networks(make_agent(seed))
        state, goal = torch.randn(512, 6), torch.randn(512, 3)
        first_context = critic.encode_state_action(state, worker(state, goal)).detach()
        optimiser = torch.optim.Adam(planner.parameters(), lr=1e-2)
        for step in range(31):
            with mhrl.frozen(critic, worker, decoder):
                objective = mhrl.planner_objective(critic, worker, planner, decoder, state, goal, hops, None,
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


@maths
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_planner_diagnostics_bound_gap_is_eq_9s_gap_and_subgoal_distances_are_in_goal_units(seed):
    """bound_gap is Q(z1^(N), z_g) - J with the z1^(N) of J itself (Eq. 8), written out here, and so
    >= 0 on every state for an MRN critic, also when decoded subgoals leave the normaliser's +-5
    (computing Q(z1, z_g) with a clamped subgoal, as mhrl once did, gave a different z1 and a
    negative gap). The subgoal distances are those of the unclamped subgoal, un-normalised."""
    info = env_info()
    agent = make_agent(seed, info, agent="hier", hops=2)
    rng = np.random.default_rng(seed)
    n, T = 3, info.horizon
    episodes = [{"state": rng.standard_normal((n, T + 1, 6)).astype(np.float32),
                 "achieved_goal": rng.standard_normal((n, T + 1, 3)).astype(np.float32),
                 "goal": np.repeat(rng.standard_normal((n, 1, 3)), T, 1).astype(np.float32),
                 "action": np.zeros((n, T, 2), np.float32)}]
    agent.goal_norm.mean, agent.goal_norm.std = torch.tensor([1.0, -2.0, 0.5]), torch.tensor([2.0, 0.5, 1.0])
    with torch.no_grad():
        agent.decoder.net[-1].weight.mul_(200.0)  # decoded goals far beyond +-5
    states = torch.from_numpy(episodes[0]["state"][:, :-1].reshape(-1, 6))
    goals = episodes[0]["goal"].reshape(-1, 3)
    critic, worker, planner, decoder = agent.critic, agent.worker, agent.planner, agent.decoder
    with torch.no_grad():
        state, goal = agent.state_norm(states), agent.goal_norm(goals)
        J = hand_eq_8(critic, worker, planner, decoder, state, goal, None, 2)
        z_g = critic.e2(torch.cat([state, goal], -1))  # z_w^(0)
        z_w1 = planner(critic.e1(torch.cat([state, worker(state, goal)], -1)), z_g)
        z_w2 = planner(critic.e1(torch.cat([state, worker(state, decoder(z_w1))], -1)), z_w1)
        subgoal = decoder(z_w2)  # D(z_w^(N)), N = 2
        assert (subgoal.abs() > agent.s.clip_normalised).any(-1).float().mean() > 0.5
        gap = -hand_distance(critic, critic.e1(torch.cat([state, worker(state, subgoal)], -1)), z_g) - J
    assert float(gap.min()) >= -1e-5  # Eq. (9) applied N times, for any MRN weights
    diagnostics = mhrl.planner_diagnostics(agent, episodes)
    assert diagnostics["bound_gap"] == pytest.approx(float(gap.mean()), rel=1e-4, abs=1e-5)
    raw_subgoal = (subgoal * agent.goal_norm.std + agent.goal_norm.mean).numpy()
    achieved = episodes[0]["achieved_goal"][:, :-1].reshape(-1, 3)
    assert diagnostics["subgoal_to_goal"] == pytest.approx(np.linalg.norm(raw_subgoal - goals, axis=-1).mean(),
                                                           rel=1e-5)
    assert diagnostics["subgoal_to_achieved"] == pytest.approx(
        np.linalg.norm(raw_subgoal - achieved, axis=-1).mean(), rel=1e-5)


# ==================================================================================================
# Eq. (10): the concat critic of the ablation (App. F) does not bound J
# ==================================================================================================
def adversarial_excess(critic_kind: str) -> float:
    """max over a batch of J - Q_direct after choosing the critic's distance weights to maximise it."""
    critic, worker, planner, decoder = networks(make_agent(0, critic=critic_kind))
    state, goal = torch.randn(256, 6), torch.randn(256, 3)
    heads = critic.f if critic_kind == "concat" else torch.nn.ModuleList([critic.phi, critic.h])
    optimiser = torch.optim.Adam(heads.parameters(), lr=1e-2)
    for step in range(101):
        excess = (mhrl.planner_objective(critic, worker, planner, decoder, state, goal, 2)
                  - direct_value(critic, worker, planner, decoder, state, goal, 2))
        if step == 100:
            return excess.max().item()
        optimiser.zero_grad()
        (-excess.mean()).backward()
        optimiser.step()


@maths
def test_concat_critic_does_not_bound_the_n_hop_objective_but_mrn_does():
    """Weights chosen to push J above the direct Q succeed for the Eq. (10) critic, never for MRN."""
    assert adversarial_excess("concat") > 0.1
    assert adversarial_excess("mrn") <= 1e-4


# ==================================================================================================
# Algorithm 1: the order of the four steps, the freezes, Polyak targets, Adam, the normalisers and
# the collection noise
# ==================================================================================================
@maths
@pytest.mark.parametrize("agent, worker", [("hier", "small"), ("hier", "quadrants"), ("flat", "capable")])
def test_each_update_step_changes_only_its_own_network_and_its_backward_reaches_no_other(monkeypatch, agent, worker):
    """In Agent.update the critic step moves only the critic, the decoder step only the decoder, the
    planner step only the planner, the worker step only the worker; targets move only in update_targets.
    And each step's loss leaves gradients on its own network only: the freezes of Algorithm 1 (critic,
    worker and decoder for the planner, lines 11-13; e2 for the decoder, lines 14-16; the critic for
    the worker) keep the others out of its backward pass, though no optimiser would step on them."""
    info = env_info(has_quadrants=True)
    hier = agent == "hier"
    a = make_agent(0, info, agent=agent, worker=worker)
    names = ["critic", "worker", "planner", "decoder", "critic_target", "worker_target"]
    record = []
    original_step = a._step

    def gradients(module):
        return [None if p.grad is None else p.grad.clone() for p in module.parameters()]

    def same(grads, module):
        return all((g is None and p.grad is None) or (g is not None and p.grad is not None and torch.equal(g, p.grad))
                   for g, p in zip(grads, module.parameters()))

    def watched_step(name, loss):
        before = {n: snapshot(getattr(a, n)) for n in names}
        grads_before = {n: gradients(getattr(a, n)) for n in names}
        original_step(name, loss)
        changed = {n for n in names if not unchanged(getattr(a, n), before[n])}
        reached = {n for n in names if not same(grads_before[n], getattr(a, n))}
        record.append((name, changed, reached))

    monkeypatch.setattr(a, "_step", watched_step)
    for seed in range(3):
        batch, triplets = synthetic_batch(info, 64, seed)
        a.update(batch, triplets if hier else None)
    expected_order = ["critic", "decoder", "planner", "worker"] if hier else ["critic", "worker"]
    assert [name for name, _, _ in record] == expected_order * 3
    for name, changed, reached in record:
        assert changed == {name}, f"the {name} step changed {sorted(changed)}"
        assert reached == {name}, f"the {name} step's loss left gradients on {sorted(reached)}"
    before = {n: snapshot(getattr(a, n)) for n in names}
    a.update_targets()
    changed = {n for n in names if not unchanged(getattr(a, n), before[n])}
    assert changed == {"critic_target", "worker_target"}


@maths
def test_planner_step_under_freeze_moves_only_the_planner():
    """Backward + Adam step of Eq. (8) under frozen(critic, worker, decoder) leaves them bit-identical."""
    critic, worker, planner, decoder = networks(make_agent(0))
    state, goal = torch.randn(64, 6), torch.randn(64, 3)
    before = {m: snapshot(m) for m in (critic, worker, planner, decoder)}
    optimiser = torch.optim.Adam(planner.parameters(), lr=1e-3)
    with mhrl.frozen(critic, worker, decoder):
        objective = mhrl.planner_objective(critic, worker, planner, decoder, state, goal, 2)
    (-objective.mean()).backward()
    optimiser.step()
    for m in (critic, worker, decoder):
        assert unchanged(m, before[m]) and all(p.grad is None for p in m.parameters())
        assert all(p.requires_grad for p in m.parameters())  # the freeze was only temporary
    assert all(p.grad is not None for p in planner.parameters())
    assert not unchanged(planner, before[planner])


@maths
def test_target_update_is_polyak_with_rho_on_the_target():
    """update_targets sets theta' <- rho theta' + (1 - rho) theta for critic and worker."""
    agent = make_agent(rho=0.9)
    with torch.no_grad():
        for p in list(agent.critic.parameters()) + list(agent.worker.parameters()):
            p.add_(1.0)
    pairs = [(agent.critic, agent.critic_target), (agent.worker, agent.worker_target)]
    expected = [[0.9 * t + 0.1 * p for p, t in zip(net.parameters(), target.parameters())] for net, target in pairs]
    agent.update_targets()
    for (_, target), wanted in zip(pairs, expected):
        for t, w in zip(target.parameters(), wanted):
            torch.testing.assert_close(t, w, rtol=0, atol=1e-6)


@maths
def test_each_network_takes_one_adam_step_of_rate_lr_on_its_own_gradient():
    """A first Adam step moves each parameter by lr * g / (|g| + 1e-8): the four optimisers are Adam
    with the settings' learning rate, each stepping on the gradient its loss left."""
    info = env_info()
    agent = make_agent(0, info, fitted=True, distinct_targets=True, lr=3e-3)
    batch, triplets = synthetic_batch(info, 16, 4)
    steps = recorded_update(agent, batch, triplets)
    assert sorted(steps) == ["critic", "decoder", "planner", "worker"]
    for name, (twin, _, grads, _) in steps.items():
        for before, grad, after in zip(getattr(twin, name).parameters(), grads, getattr(agent, name).parameters()):
            expected = before - 3e-3 * grad / (grad.abs() + 1e-8)
            torch.testing.assert_close(after, expected, rtol=0, atol=1e-6, msg=lambda m, name=name: f"{name}: {m}")


@maths
def test_normaliser_clips_raw_inputs_floors_the_std_and_clips_normalised_outputs():
    """Statistics of raw values clipped to +-200, accumulated over batches; std floored at 0.01; the
    output is clip((clip(x, +-200) - mean) / std, +-5). Checked by hand on three columns."""
    norm = mhrl.Normaliser(3, std_floor=0.01, clip_raw=200.0, clip_normalised=5.0)
    norm.update(np.array([[1.0, 5.0, 300.0]]))
    norm.update(np.array([[3.0, 5.0, -300.0]]))  # two batches: running sums, not the last batch only
    # column 0: mean 2, std 1; column 1: constant, std 0 -> floor 0.01; column 2: clipped to +-200, std 200
    torch.testing.assert_close(norm.mean, torch.tensor([2.0, 5.0, 0.0]))
    torch.testing.assert_close(norm.std, torch.tensor([1.0, 0.01, 200.0]))
    out = norm(np.array([[4.0, 5.02, 1000.0], [12.0, 4.9, -50.0], [-1.0, 5.0, 0.0]], np.float32))
    expected = torch.tensor([[2.0, 2.0, 1.0],  # 1000 is clipped to 200 before normalising
                             [5.0, -5.0, -0.25],  # 10 and -10 are clipped to +-5 after
                             [-3.0, 0.0, 0.0]])
    torch.testing.assert_close(out, expected, rtol=1e-4, atol=1e-4)


@maths
def test_normaliser_statistics_come_from_her_relabelled_samples_of_the_stored_episodes():
    """update_normalisers fits the goal normaliser on HER goals (relabelled with probability
    relabel_prob = 0.8) and the state normaliser on the transitions' states s_t, t in 0..T-1."""
    info = env_info(4, 2, 2, horizon=10)
    agent = make_agent(info=info, relabel_prob=0.8)
    n, T = 400, 10
    episodes = coded_episodes(n, T, 4, 2, 2, spacing=0.0)  # achieved goals (e, 0), states (e, t)
    episodes["goal"][:] = 10.0  # desired goal 10 everywhere, achieved goal 0 in coordinate 1
    agent.update_normalisers(episodes, np.random.default_rng(0), lambda achieved, goal: -np.ones(len(goal)))
    # Goal coordinate 1 is 0 when relabelled, 10 when not: mean 10 * (1 - 0.8) = 2, std 10 * 0.4 = 4.
    assert abs(agent.goal_norm.mean[1].item() - 2.0) < 0.3
    assert abs(agent.goal_norm.std[1].item() - 4.0) < 0.3
    # State coordinate 1 is t, uniform in 0..9: mean 4.5 (4.5 +- 0.05 here; s_{t+1} would give 5.5).
    assert abs(agent.state_norm.mean[1].item() - 4.5) < 0.25


@maths
def test_normaliser_denormalise_inverts_the_normalisation_inside_the_clips():
    """denormalise(normalise(x)) = x for x within the clips: a decoded subgoal maps back to env units."""
    norm = mhrl.Normaliser(3, std_floor=0.01, clip_raw=200.0, clip_normalised=5.0)
    norm.update(np.random.default_rng(0).normal([1.0, -2.0, 0.5], [2.0, 0.5, 1.0], size=(500, 3)))
    x = torch.tensor([[1.5, -2.2, 0.4], [0.0, -1.0, 2.0]])
    torch.testing.assert_close(norm.denormalise(norm(x)), x)
    torch.testing.assert_close(norm.denormalise(torch.zeros(1, 3)), norm.mean[None])


def acting_constantly(agent, action):
    """The agent, its worker changed to output the given action in every state (a zero last layer)."""
    with torch.no_grad():
        agent.worker.experts[0][-1].weight.zero_()
        agent.worker.experts[0][-1].bias.copy_(torch.atanh(torch.tensor(action)))
    return agent


@maths
def test_collection_noise_is_gaussian_of_scale_action_noise_clipped_to_the_unit_box():
    """With random_action_prob = 0: a + action_noise * N(0, 1), clipped to [-1, 1]. Worker output 0
    shows the scale and the shape, 0.9 and -0.9 show both clip ends (P(N > 0.5) = 0.3085)."""
    agent = acting_constantly(make_agent(info=env_info(6, 3, 3), agent="flat", action_noise=0.2,
                                         random_action_prob=0.0), [0.0, 0.9, -0.9])
    states, goals = np.zeros((20000, 6), np.float32), np.zeros((20000, 3), np.float32)
    np.testing.assert_allclose(agent.act(states, goals), np.tile([0.0, 0.9, -0.9], (20000, 1)), atol=1e-6)
    action = agent.act(states, goals, np.random.default_rng(0))
    noise = action[:, 0]
    assert abs(noise.mean()) < 0.01 and abs(noise.std() - 0.2) < 0.006
    assert abs((np.abs(noise) < 0.2).mean() - 0.6827) < 0.015  # Gaussian, not uniform (0.577 there)
    assert action.max() == 1.0 and action.min() == -1.0
    assert abs((action[:, 1] == 1.0).mean() - 0.3085) < 0.015
    assert abs((action[:, 2] == -1.0).mean() - 0.3085) < 0.015
    inside = action[:, 1] < 1.0
    assert abs(action[inside, 1].mean() - (0.9 - 0.2 * 0.5092)) < 0.01  # E[0.9 + 0.2 N | N < 0.5]


@maths
def test_random_actions_replace_whole_actions_with_probability_random_action_prob_uniformly():
    """With action_noise = 0: each action is replaced, all coordinates at once, with probability
    random_action_prob = 0.3, by one uniform on [-1, 1]^A."""
    agent = acting_constantly(make_agent(info=env_info(6, 3, 3), agent="flat", action_noise=0.0,
                                         random_action_prob=0.3), [0.9, -0.9, 0.0])
    states, goals = np.zeros((20000, 6), np.float32), np.zeros((20000, 3), np.float32)
    action = agent.act(states, goals, np.random.default_rng(0))
    replaced = np.abs(action - np.array([0.9, -0.9, 0.0])) > 1e-6
    np.testing.assert_array_equal(replaced.all(1), replaced.any(1))
    assert abs(replaced[:, 0].mean() - 0.3) < 0.015
    uniform = action[replaced[:, 0]]
    assert abs(uniform.mean()) < 0.02 and abs(uniform.std() - (1 / 3) ** 0.5) < 0.01
    assert uniform.min() < -0.99 and uniform.max() > 0.99
    assert abs((uniform < 0).mean() - 0.5) < 0.02


# ==================================================================================================
# Algorithms 2 and 3: acting (Algorithm 2 is Algorithm 3 with N = 1)
# ==================================================================================================
@maths
def test_one_hop_action_selection_is_algorithm_2():
    """Agent.act with hops = 1 and no noise returns Algorithm 2's action, written out line by line.

    The decoder is scaled up so that decoded subgoals leave the normaliser's +-5 on many rows: the
    worker gets them as they are (tutorial Sec. 8 item 2), and a clamp would fail the test."""
    info = env_info(6, 3, 2)
    agent = make_agent(0, info, agent="hier", hops=1)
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
        assert (g_sub.abs() > agent.s.clip_normalised).any(dim=1).float().mean() > 0.1
        a_t = worker(s_t, g_sub)  # line 8
    np.testing.assert_allclose(agent.act(raw_state, raw_goal), a_t.numpy(), rtol=0, atol=1e-6)


@maths
@pytest.mark.parametrize("worker", ["small", "quadrants"])
def test_two_hop_action_selection_is_algorithm_3_written_out(worker):
    """Agent.act with N = 2 and no noise returns Algorithm 3's action, line by line: the first hop's
    worker is aimed at the final goal (tutorial Sec. 8 item 1), the second hop's at the decoded first
    waypoint, and the action at the decoded second waypoint, unclamped even beyond +-5 (Sec. 8 item 2)."""
    info = env_info(6, 3, 2, has_quadrants=True)
    agent = make_agent(1, info, fitted=True, distinct_targets=True, hops=2, worker=worker)
    with torch.no_grad():
        agent.decoder.net[-1].weight.mul_(20.0)  # decoded goals beyond +-5 on some rows
    rng = np.random.default_rng(1)
    raw_state, raw_goal = rng.normal(0.5, 2.0, (200, 6)), rng.normal(-0.3, 0.7, (200, 3))
    critic, pi_ll, pi_hl, decoder = agent.critic, agent.worker, agent.planner, agent.decoder
    quadrant = quadrants_of(agent, raw_state)
    with torch.no_grad():
        s_t, g_final = agent.state_norm(raw_state), agent.goal_norm(raw_goal)
        z_w0 = critic.e2(torch.cat([s_t, g_final], -1))  # line 4
        a_est = pi_ll(s_t, g_final, quadrant)  # hop 1, line 7
        z_w1 = pi_hl(critic.e1(torch.cat([s_t, a_est], -1)), z_w0)  # lines 8-9
        g_w1 = decoder(z_w1)  # hop 2, line 6
        a_est = pi_ll(s_t, g_w1, quadrant)  # line 7
        z_w2 = pi_hl(critic.e1(torch.cat([s_t, a_est], -1)), z_w1)  # lines 8-9
        g_subgoal = decoder(z_w2)  # line 12
        assert (g_subgoal.abs() > 5).any(1).float().mean() > 0.1
        a_t = pi_ll(s_t, g_subgoal, quadrant)  # line 13
    np.testing.assert_allclose(agent.act(raw_state, raw_goal), a_t.numpy(), rtol=0, atol=1e-6)
    agent.hierarchical = False  # the flat baseline acts with pi_ll(s, g)
    np.testing.assert_allclose(agent.act(raw_state, raw_goal), pi_ll(s_t, g_final, quadrant).detach().numpy(),
                               rtol=0, atol=1e-6)


@maths
def test_acting_flat_makes_a_hierarchical_agent_act_as_the_flat_baseline():
    info = env_info()
    agent = make_agent(0, info, agent="hier")
    rng = np.random.default_rng(0)
    state, goal = rng.standard_normal((5, 6)).astype(np.float32), rng.standard_normal((5, 3)).astype(np.float32)
    planned = agent.act(state, goal)
    with mhrl.acting_flat(agent):
        flat = agent.act(state, goal)
    assert agent.hierarchical
    with torch.no_grad():
        direct = agent.worker(agent.state_norm(state), agent.goal_norm(goal)).numpy()
    assert np.array_equal(flat, direct) and not np.allclose(planned, direct)


# ==================================================================================================
# The quadrant ensemble (Sec. 5.4): four small workers, each row to the expert of its raw (x, y)
# ==================================================================================================
@maths
def test_quadrant_of_numbers_the_four_sign_patterns_of_x_and_y():
    """quadrant_of gives 0..3 by the signs of (x, y) and ignores the other state entries."""
    states = np.array([[-1.0, -2.0, 9, 9], [1.0, -2.0, -9, 9], [-1.0, 2.0, 9, -9], [1.0, 2.0, -9, -9],
                       [0.0, 0.0, 0, 0]])
    np.testing.assert_array_equal(mhrl.quadrant_of(states), [0, 1, 2, 3, 3])


@maths
def test_quadrant_worker_routes_each_row_to_its_quadrants_expert_only():
    """Worker(experts=4): a row's action is tanh(expert[q](row)), and its loss reaches expert q only."""
    worker = make_agent(0, env_info(4, 2, 2, has_quadrants=True), worker="quadrants").worker  # 4 x [8]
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


@maths
def test_agent_routes_by_the_raw_position_not_the_normalised_one():
    """Agent.act picks the expert from the raw (x, y) sign even when normalisation flips the sign."""
    a = make_agent(0, env_info(4, 2, 2, has_quadrants=True), agent="flat", worker="quadrants", reg=None)
    a.state_norm.update(np.array([[5.0, 5.0, 0, 0], [7.0, 7.0, 1, 1]]))  # mean x, y = 6: signs flip
    raw_state = np.array([[1.0, 2.0, 0.3, 0.1], [-1.0, 3.0, 0.0, 0.2], [2.0, -1.0, 0.5, 0.5]], np.float32)
    raw_goal = np.zeros((3, 2), np.float32)
    action = a.act(raw_state, raw_goal)
    x = torch.cat([a.state_norm(raw_state), a.goal_norm(raw_goal)], -1)
    for row, q in enumerate(mhrl.quadrant_of(raw_state)):
        expected = torch.tanh(a.worker.experts[q](x[row:row + 1]))[0].detach().numpy()
        np.testing.assert_allclose(action[row], expected, atol=1e-6)


@maths
def test_td_target_takes_the_next_action_from_the_next_states_quadrant(monkeypatch):
    """In Agent.update the target worker acts on s' with the quadrant of s' (raw), the worker on s with s's."""
    info = env_info(4, 2, 2, has_quadrants=True)
    agent = make_agent(0, info, agent="hier", worker="quadrants")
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


@maths
@pytest.mark.parametrize("env_id", ["FetchPush-v4", "PointMaze_Medium_Diverse_GR-v3"])
def test_four_small_workers_have_fewer_parameters_than_one_capable_worker(env_id):
    """With the default sizes (8 vs 3 x 256), the quadrant ensemble is far smaller than the capable worker."""
    _, info = mhrl.probe_env(env_id)
    def count(worker):  # worker sizes are the Settings defaults; hidden only shrinks the critic here
        agent = make_agent(info=info, settings=mhrl.Settings(worker=worker, hidden=8))
        return sum(p.numel() for p in agent.worker.parameters())

    small, quadrants, capable = count("small"), count("quadrants"), count("capable")
    assert quadrants == 4 * small
    assert quadrants < capable / 10, (quadrants, capable)


# ##################################################################################################
# PART II. THE PLUMBING: runs, files, interrupts, precision, presets, command line, bad input.
# ##################################################################################################
# The one schedule of the runs through main() (the other is LEARNING_RUN, at the end): two cycles, each
# of two episodes and three updates of 16, so that the log's update count (cycles x updates) tells
# cycles from updates. On FetchPush (50-step episodes) an epoch takes about a second in this process.
# TINY_PRESET is the same schedule as a --preset. The precision is auto (at batch 16, bf16 only on AMX),
# except for the runs that a fresh process resumes or repeats, which give --precision fp32: under
# bf16 a resumed run's planner diagnostics (bound_gap, subgoal_to_*) were seen to differ from an
# uninterrupted run's in the third digit.
TINY_SCHEDULE = {"cycles": 2, "episodes": 2, "updates": 3, "batch_size": 16, "eval_episodes": 2}
TINY = [*(arg for key, value in TINY_SCHEDULE.items() for arg in ("--" + key.replace("_", "-"), str(value))),
        "--hidden", "16", "--threads", "1"]
TINY_PRESET = {"PointMaze": {**TINY_SCHEDULE, "vector": "sync"}}
CYCLES, EPISODES, UPDATES, BATCH = (TINY_SCHEDULE[k] for k in ("cycles", "episodes", "updates", "batch_size"))


TIMING_COLUMNS = {"collect_seconds", "update_seconds", "eval_seconds", "epoch_seconds", "wall_seconds"}


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def run_main(capsys, args):
    """mhrl.main in-process: (return code, stdout, stderr)."""
    rc = mhrl.main(args)
    out, err = capsys.readouterr()
    return rc, out, err


def one_error_line(err: str) -> str:
    """The single line of stderr (asserting it is one line, no traceback)."""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# ==================================================================================================
# Runs through main(): log, checkpoint, --eval, --resume, seeding
# ==================================================================================================
REQUIRED_COLUMNS = ["epoch", "env_steps", "updates", "success_rate", "critic_loss", "worker_loss", "planner_loss",
                    "decoder_loss", "collect_seconds", "update_seconds", "eval_seconds", "wall_seconds"]


def numbers(rows):
    """A log's rows without their timings, nor code_commit: a commit made while the suite runs (a results
    runner's --commit) changes HEAD between a subprocess's run and this process's cached provenance."""
    return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS | {"code_commit"}} for row in rows]


def test_main_logs_checkpoints_evaluates_and_resumes_exactly(tmp_path, capsys, env_id="FetchPush-v4", horizon=50):
    """main writes the CSV and a weights_only checkpoint; --eval reloads it; 2 epochs in one go equal
    1 epoch + 1 resumed epoch (log and final networks); the same seed repeats, another seed does not."""
    run = lambda name, *extra: run_main(capsys, ["--env", env_id, *TINY, "--log", str(tmp_path / f"{name}.csv"),  # noqa: E731
                                                 "--save", str(tmp_path / f"{name}.pt"), *extra])
    assert run("whole", "--epochs", "2")[0] == 0
    rows = read_csv(tmp_path / "whole.csv")
    assert set(REQUIRED_COLUMNS) <= set(rows[0])
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    assert [int(r["env_steps"]) for r in rows] == [CYCLES * EPISODES * horizon, 2 * CYCLES * EPISODES * horizon]
    assert [int(r["updates"]) for r in rows] == [CYCLES * UPDATES, 2 * CYCLES * UPDATES]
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


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """(checkpoint, log) of a finished one-epoch FetchPush run, for tests that read them or copy them."""
    folder = tmp_path_factory.mktemp("finished_run")
    checkpoint, log = folder / "run.pt", folder / "run.csv"
    assert mhrl.main(["--env", "FetchPush-v4", *TINY, "--precision", "fp32", "--vector", "sync", "--epochs", "1",
                      "--log", str(log), "--save", str(checkpoint)]) == 0
    return checkpoint, log


def test_the_flat_acting_evaluation_runs_every_k_epochs_and_changes_nothing_else(tmp_path, capsys):
    """--flat-acting-every K: success_rate_flat_acting at epochs K, 2K, ..., empty at the others, and
    the same value where it runs as with K = 1; every other number is the same (fp32)."""
    rows = {}
    for every in ["1", "2"]:
        log = tmp_path / f"every{every}.csv"
        assert run_main(capsys, ["--env", "FetchPush-v4", *TINY, "--epochs", "3", "--precision", "fp32",
                                 "--vector", "sync", "--flat-acting-every", every, "--log", str(log)])[0] == 0
        rows[every] = read_csv(log)
    assert [r["success_rate_flat_acting"] != "" for r in rows["2"]] == [False, True, False]  # epoch 2 only
    assert [r["flat_acting_every"] for r in rows["2"]] == ["2"] * 3
    for every_epoch, some_epochs in zip(rows["1"], rows["2"]):
        for key, value in every_epoch.items():
            if key not in TIMING_COLUMNS | {"flat_acting_every"} and some_epochs["success_rate_flat_acting"] != "":
                assert some_epochs[key] == value, key
            elif key not in TIMING_COLUMNS | {"flat_acting_every", "success_rate_flat_acting"}:
                assert some_epochs[key] == value, key


def test_the_log_has_the_planners_diagnostics_for_hier_and_leaves_them_empty_for_flat(tmp_path, capsys):
    for agent in ["hier", "flat"]:
        log = tmp_path / f"{agent}.csv"
        rc, _, _ = run_main(capsys, ["--env", "PointMaze_Medium_Diverse_GR-v3", "--agent", agent, "--epochs", "1",
                                     *TINY, "--flat-acting-every", "1", "--log", str(log)])
        assert rc == 0
        row = read_csv(log)[0]
        diagnostics = ["success_rate_flat_acting", "bound_gap", "subgoal_to_goal", "subgoal_to_achieved"]
        if agent == "hier":
            assert all(row[k] not in ("", "nan") for k in diagnostics)
            assert float(row["bound_gap"]) >= -1e-5
            assert 0 <= float(row["success_rate_flat_acting"]) <= 1
        else:
            assert all(row[k] == "" for k in diagnostics)
        # The penalty part of worker_loss, for both agents: weight * mean((a / max_action)^2) lies in
        # [0, weight] (tanh actions), and the rest of worker_loss, mean(-Q) = a mean MRN distance, is >= 0.
        penalty = float(row["action_penalty"])
        assert 0 <= penalty <= mhrl.Settings().action_penalty
        assert penalty <= float(row["worker_loss"]) + 1e-6


def test_a_flag_on_the_command_line_counts_as_given_even_at_its_default_value(tmp_path, capsys, monkeypatch,
                                                                               finished_run):
    """parse_args's `given` is exactly the flags on the command line, however spelt and whatever their
    values: so `--resume run.pt --epochs 100` trains to epoch 100 though 100 is the default and the run
    was started with --epochs 1, and `--eval run.pt --episodes 20` runs 20 envs side by side."""
    _, given = mhrl.parse_args(["--resume", "x.pt", "--epochs", "100", "--episodes=20", "--eval-ep", "5",
                                "--seed", "0"])
    assert given == {"resume", "epochs", "episodes", "eval_episodes", "seed"}
    assert mhrl.parse_args([])[1] == set()

    asked = {}

    def train(trainer, log_path="", save_path=""):
        asked["epochs"] = trainer.s.epochs
        return trainer.log_rows

    def evaluate(agent, envs, *args, **kwargs):
        asked["envs"] = envs.num_envs
        return 0.0

    monkeypatch.setattr(mhrl.Trainer, "train", train)
    monkeypatch.setattr(mhrl, "evaluate", evaluate)
    checkpoint, _ = finished_run
    shutil.copy(checkpoint, tmp_path / "run.pt")
    rc, _, err = run_main(capsys, ["--resume", str(tmp_path / "run.pt"), "--epochs", "100",
                                   "--log", str(tmp_path / "run.csv")])
    assert rc == 0 and asked["epochs"] == 100, err
    rc, _, err = run_main(capsys, ["--eval", str(checkpoint), "--episodes", "20", "--eval-episodes", "2",
                                   "--threads", "1"])
    assert rc == 0 and asked["envs"] == 20, err


def test_eval_refuses_a_flag_that_conflicts_with_the_checkpoint_and_takes_one_that_repeats_it(capsys, finished_run):
    checkpoint, _ = finished_run  # a FetchPush run with --hidden 16
    rc, _, err = run_main(capsys, ["--eval", str(checkpoint), "--hidden", "32", "--threads", "1"])
    assert rc == 2 and one_error_line(err).startswith("mhrl.py: error: --hidden 32 differs from the checkpoint's 16"), err
    rc, _, err = run_main(capsys, ["--eval", str(checkpoint), "--env", "FetchSlide-v4", "--threads", "1"])
    assert rc == 2 and "--env FetchSlide-v4 differs from the checkpoint's FetchPush-v4" in err, err
    rc, out, err = run_main(capsys, ["--eval", str(checkpoint), "--env", "FetchPush-v4", "--hidden", "16",
                                     "--precision", "bf16", "--eval-episodes", "2", "--threads", "1"])
    assert rc == 0 and "FetchPush-v4 hier agent, small worker, epoch 1: success rate" in out, err


def test_load_trained_gives_the_checkpoints_agent_with_its_changes_and_restores_checks(tmp_path, finished_run):
    checkpoint, _ = finished_run
    trainer = mhrl.load_trained(str(checkpoint), eval_episodes=3, threads=1)
    try:
        state = torch.load(checkpoint, weights_only=True)
        assert trainer.epoch == state["training"]["epoch"] == 1 and trainer.s.eval_episodes == 3
        for name, tensors in state["agent"]["networks"].items():
            for key, value in tensors.items():
                assert torch.equal(getattr(trainer.agent, name).state_dict()[key], value), (name, key)
        again = mhrl.load_trained(str(checkpoint))
        try:
            assert torch.equal(trainer.agent.goal_norm.mean, again.agent.goal_norm.mean)
        finally:
            again.close()
    finally:
        trainer.close()
    first_weight = next(iter(state["agent"]["networks"]["critic"]))
    state["agent"]["networks"]["critic"][first_weight] = torch.zeros(3)
    torch.save(state, tmp_path / "damaged.pt")
    with pytest.raises(mhrl.UsageError, match="does not fit its own settings: agent.networks.critic"):
        mhrl.load_trained(str(tmp_path / "damaged.pt"))


def test_every_log_row_and_checkpoint_names_the_code_that_made_it(tmp_path, finished_run):
    """code_sha256 is the running mhrl.py's hash; code_commit is HEAD only while that file is committed
    and unchanged there; the torch version and the CPU's AMX flag come with it."""
    checkpoint, log = finished_run
    with open(os.path.join(HERE, "mhrl.py"), "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()[:12]
    row = read_csv(log)[0]
    assert row["code_sha256"] == digest and row["torch_version"] == torch.__version__
    assert row["cpu_amx"] == str(mhrl.cpu_has_amx_bf16())
    assert torch.load(checkpoint, weights_only=True)["provenance"]["code_sha256"] == digest
    repo = tmp_path / "repo"
    repo.mkdir()
    copy = repo / "mhrl.py"
    shutil.copy(os.path.join(HERE, "mhrl.py"), copy)
    git = ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t", "-c", "safe.directory=*"]
    subprocess.run([*git, "init", "-q"], check=True)
    assert mhrl.code_provenance.__wrapped__(str(copy))["code_commit"] == ""  # not committed yet
    subprocess.run([*git, "add", "mhrl.py"], check=True)
    subprocess.run([*git, "commit", "-qm", "x"], check=True)
    head = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    assert mhrl.code_provenance.__wrapped__(str(copy)) == {"code_sha256": digest, "code_commit": head,
                                                           "torch_version": str(torch.__version__),
                                                           "cpu_amx": mhrl.cpu_has_amx_bf16()}
    copy.write_text(copy.read_text() + "\n# edited\n")
    edited = mhrl.code_provenance.__wrapped__(str(copy))
    assert edited["code_commit"] == "" and edited["code_sha256"] != digest


def test_every_log_row_records_the_settings_that_make_the_run(finished_run):
    """A CSV read alone says which run it is: task, agent, worker, critic, hops, lambda, seed, schedule
    and batch size, as the checkpoint's settings hold them."""
    checkpoint, log = finished_run
    row, saved = read_csv(log)[0], torch.load(checkpoint, weights_only=True)["settings"]
    assert {k: row[k] for k in ["env", "agent", "worker", "critic", "hops", "lam", "seed"]} == {
        "env": "FetchPush-v4", "agent": "hier", "worker": "small", "critic": "mrn", "hops": "2", "lam": "1.0",
        "seed": str(saved["seed"])}
    assert {k: int(row[k]) for k in ["cycles", "episodes", "updates_per_cycle", "batch_size", "eval_episodes"]} == {
        "cycles": CYCLES, "episodes": EPISODES, "updates_per_cycle": UPDATES, "batch_size": BATCH,
        "eval_episodes": TINY_SCHEDULE["eval_episodes"]}
    assert int(row["updates"]) == CYCLES * UPDATES  # the counter, not the setting


# ==================================================================================================
# The edge split: a plan every K steps, plans D steps late, the worker exported alone
# ==================================================================================================
def test_the_subgoal_at_step_t_was_planned_at_the_last_replanning_step_that_has_arrived():
    def planned(K, D):
        return [mhrl.subgoal_planned_at(t, K, D) for t in range(12)]
    assert planned(1, 0) == list(range(12))
    assert planned(5, 0) == [0] * 5 + [5] * 5 + [10] * 2
    assert planned(1, 2) == [0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
    assert planned(5, 1) == [0] * 6 + [5] * 5 + [10]  # step 5's plan arrives at step 6


def algorithm_3_episodes(agent, envs, info, rng, explore):
    """run_episodes as it was before --replan-every: Agent.act plans at every step."""
    n, T = envs.num_envs, info.horizon
    states, actions = [], []
    obs, _ = envs.reset(seed=[int(x) for x in rng.integers(0, 2 ** 31 - 1, n)])
    for _ in range(T):
        states.append(obs["observation"])
        actions.append(agent.act(obs["observation"], obs["desired_goal"], rng if explore else None))
        obs, _, _, _, _ = envs.step(actions[-1] * info.max_action)
    return np.stack(states, 1).astype(np.float32), np.stack(actions, 1)  # as the episodes store them


@pytest.fixture(scope="module")
def fetch_agent_and_envs():
    """A hierarchical FetchPush agent with fitted normalisers (from one collected episode per env) and
    a sync vector env of two envs."""
    trainer = mhrl.Trainer(tiny_settings(env="FetchPush-v4", episodes=2, eval_episodes=2, vector="sync",
                                         precision="fp32"))
    trainer.open_envs()
    episodes, _ = mhrl.run_episodes(trainer.agent, trainer.envs, trainer.info, np.random.default_rng(9), True)
    trainer.agent.update_normalisers(episodes, np.random.default_rng(9), trainer.reward_fn)
    yield trainer.agent, trainer.envs, trainer.info
    trainer.close()


@pytest.mark.parametrize("explore", [False, True])
def test_a_plan_at_every_step_without_delay_gives_algorithm_3s_actions_to_the_last_bit(fetch_agent_and_envs, explore):
    agent, envs, info = fetch_agent_and_envs
    states, actions = algorithm_3_episodes(agent, envs, info, np.random.default_rng(4), explore)
    episodes, _ = mhrl.run_episodes(agent, envs, info, np.random.default_rng(4), explore, 1, 0)
    assert np.array_equal(episodes["state"][:, :-1], states) and np.array_equal(episodes["action"], actions)


@pytest.mark.parametrize("replan_every, plan_delay", [(5, 0), (5, 2), (1, 3), (7, 9)])
def test_the_worker_acts_on_the_plan_made_from_the_state_of_its_replanning_step(
        fetch_agent_and_envs, monkeypatch, replan_every, plan_delay):
    """With --replan-every K and --plan-delay D, the planner runs ceil(T / K) times per episode, and
    the action at step t is the worker's on the plan made from the state at subgoal_planned_at(t)."""
    agent, envs, info = fetch_agent_and_envs
    plans = []
    monkeypatch.setattr(agent, "plan", lambda state, goal, plan=agent.plan: plans.append(1) or plan(state, goal))
    episodes, _ = mhrl.run_episodes(agent, envs, info, np.random.default_rng(5), False, replan_every, plan_delay)
    monkeypatch.undo()
    assert len(plans) == -(-info.horizon // replan_every)
    goal = episodes["goal"][:, 0]
    assert all(np.array_equal(episodes["goal"][:, t], goal) for t in range(info.horizon))  # one goal per episode
    for t in range(info.horizon):
        source = mhrl.subgoal_planned_at(t, replan_every, plan_delay)
        subgoal = agent.plan(episodes["state"][:, source], goal)
        assert np.array_equal(episodes["action"][:, t], agent.act(episodes["state"][:, t], goal, subgoal=subgoal)), t
    if replan_every > 1:  # it differs from a plan at every step
        states, actions = algorithm_3_episodes(agent, envs, info, np.random.default_rng(5), False)
        assert not np.array_equal(episodes["action"], actions)


def test_replanning_and_delay_are_logged_taken_by_eval_and_refused_for_the_flat_agent(tmp_path, capsys):
    checkpoint, log = tmp_path / "run.pt", tmp_path / "run.csv"
    rc, _, err = run_main(capsys, ["--env", "FetchPush-v4", *TINY, "--epochs", "1", "--replan-every", "5",
                                   "--plan-delay", "1", "--log", str(log), "--save", str(checkpoint)])
    assert rc == 0, err
    row = read_csv(log)[0]
    assert (row["replan_every"], row["plan_delay"]) == ("5", "1")
    assert mhrl.settings_from_checkpoint(mhrl.load_checkpoint(str(checkpoint))).replan_every == 5
    rc, out, err = run_main(capsys, ["--eval", str(checkpoint), "--eval-episodes", "2", "--replan-every", "2",
                                     "--plan-delay", "3"])
    assert rc == 0 and "a plan every 2 steps, 3 steps late" in out, err
    rc, out, err = run_main(capsys, ["--eval", str(checkpoint), "--eval-episodes", "2", "--replan-every", "1",
                                     "--plan-delay", "0"])  # the checkpoint's own are 5 and 1
    assert rc == 0 and "episodes, fp32 products\n" in out and "a plan" not in out, err  # Algorithm 3: not mentioned
    rc, out, err = run_main(capsys, ["--eval", str(checkpoint), "--eval-episodes", "2", "--replan-every", "1"])
    assert rc == 0 and "a plan at every step, 1 step late" in out, err
    rc, _, err = run_main(capsys, ["--env", "FetchPush-v4", "--agent", "flat", *TINY, "--replan-every", "2"])
    assert rc == 2 and "need --agent hier" in err and len(err.strip().splitlines()) == 1
    rc, _, err = run_main(capsys, ["--env", "FetchPush-v4", *TINY, "--replan-every", "0"])
    assert rc == 2 and "--replan-every must be at least 1" in err


def test_closing_a_trainer_closes_every_env_it_made_the_probe_env_too():
    """Trainer.close closes the env probe_env built (kept for its compute_reward) as well as the
    vector env; before, the probe env was left open."""
    trainer = mhrl.Trainer(tiny_settings(env="FetchPush-v4", episodes=2, eval_episodes=2, vector="sync"))
    trainer.open_envs()
    closed = []
    for name in ("env", "envs"):
        env = getattr(trainer, name)
        env.close = lambda real=env.close, name=name: closed.append(name) or real()
    trainer.close()
    assert sorted(closed) == ["env", "envs"]


# ==================================================================================================
# A run's files are its own
# ==================================================================================================
def test_a_fresh_run_refuses_a_log_or_checkpoint_that_exists_unless_told_to_overwrite(tmp_path, capsys,
                                                                                      finished_run):
    """A fresh run given an existing --log or --save stops before training with one line naming the
    file and --overwrite, and leaves the file as it was; with --overwrite the log holds the new run's
    rows only (not two runs mixed) and the checkpoint is the new run's."""
    checkpoint, log = finished_run
    old_log, old_checkpoint = tmp_path / "old.csv", tmp_path / "old.pt"
    shutil.copy(log, old_log)
    shutil.copy(checkpoint, old_checkpoint)
    before = {path: path.read_bytes() for path in (old_log, old_checkpoint)}
    def run(*extra):
        return run_main(capsys, ["--env", "FetchPush-v4", *TINY, "--precision", "fp32", "--vector", "sync",
                                 "--epochs", "1", "--seed", "1", *extra])
    for args, taken in [(["--log", str(old_log)], "old.csv"), (["--save", str(old_checkpoint)], "old.pt"),
                        (["--log", str(old_log), "--save", str(tmp_path / "new.pt")], "old.csv")]:
        rc, _, err = run(*args)
        line = one_error_line(err)
        assert rc == 2 and taken in line and "--overwrite" in line, err
    assert {path: path.read_bytes() for path in before} == before
    assert sorted(os.listdir(tmp_path)) == ["old.csv", "old.pt"]

    rc, _, err = run("--log", str(old_log), "--save", str(old_checkpoint), "--overwrite")
    assert rc == 0, err
    rows = read_csv(old_log)
    assert [r["epoch"] for r in rows] == ["1"] and rows[0]["critic_loss"] != read_csv(log)[0]["critic_loss"]
    assert torch.load(old_checkpoint, weights_only=True)["settings"]["seed"] == 1


def test_resuming_a_copy_of_a_checkpoint_never_writes_the_original_runs_files(tmp_path, capsys):
    """A run saves a.pt and logs a.csv; a copy of a.pt taken after epoch 1 is resumed once the run has
    gone on to epoch 2. The copy does not take a.csv unless given --log (one line says so), and with
    --log new/copy.csv (in a folder that does not exist yet) it saves to itself and leaves a.pt and
    a.csv byte for byte as they were; its rows are those of the original run."""
    a_pt, a_csv, copy_pt, copy_csv = (tmp_path / name for name in ["a.pt", "a.csv", "copy.pt", "new/copy.csv"])
    rc, _, err = run_main(capsys, ["--env", "FetchPush-v4", *TINY, "--precision", "fp32", "--vector", "sync",
                                   "--epochs", "1", "--save", str(a_pt), "--log", str(a_csv)])
    assert rc == 0, err
    shutil.copy(a_pt, copy_pt)
    assert run_main(capsys, ["--resume", str(a_pt), "--epochs", "2"])[0] == 0
    original = {path: path.read_bytes() for path in (a_pt, a_csv)}

    rc, _, err = run_main(capsys, ["--resume", str(copy_pt), "--epochs", "2"])
    assert rc == 2 and "--log" in one_error_line(err), err
    rc, _, err = run_main(capsys, ["--resume", str(copy_pt), "--epochs", "2", "--log", str(copy_csv)])
    assert rc == 0, err
    assert {path: path.read_bytes() for path in original} == original
    assert torch.load(copy_pt, weights_only=True)["training"]["epoch"] == 2
    assert numbers(read_csv(copy_csv)) == numbers(read_csv(a_csv))


UNWRITABLE = [  # (flag, the path given, relative to tmp_path unless absolute)
    ("--log", "folder"), ("--save", "folder"), ("--save", "a_file/run.pt"), ("--log", "/proc/mhrl-test/log.csv"),
]


@pytest.mark.parametrize("flag, path", UNWRITABLE, ids=[" ".join(u) for u in UNWRITABLE])
def test_an_unwritable_log_or_checkpoint_is_refused_before_any_env_is_built(tmp_path, capsys, monkeypatch, flag, path):
    """A --log or --save that is a folder, lies under a file, or in a folder that cannot be created
    stops the run with one line naming it, before an env is built (not after the first epoch)."""
    (tmp_path / "folder").mkdir()
    (tmp_path / "a_file").write_text("a file\n")
    monkeypatch.setattr(mhrl, "probe_env", lambda env_id: pytest.fail("an env was built before the paths were checked"))
    rc, _, err = run_main(capsys, ["--env", "FetchPush-v4", *TINY, "--precision", "fp32", "--epochs", "1",
                                   flag, str(tmp_path / path)])
    line = one_error_line(err)
    assert rc == 2 and flag in line and path in line, err
    assert sorted(os.listdir(tmp_path)) == ["a_file", "folder"] and not os.listdir(tmp_path / "folder")


def test_a_failed_save_keeps_the_previous_checkpoint_and_leaves_no_temporary_file(tmp_path, capsys, monkeypatch):
    """When the disk fills during epoch 2's checkpoint write (some bytes written, then the error a full
    disk gives), the run stops with one line and exit code 1; checkpoint and log stay at epoch 1 and
    no temporary or lock file is left behind."""
    real_save, saves = torch.save, []

    def save_until_the_disk_is_full(obj, f, *args, **kwargs):
        saves.append(f)
        if len(saves) == 1:
            return real_save(obj, f, *args, **kwargs)
        if isinstance(f, (str, os.PathLike)):
            with open(f, "wb") as partial:
                partial.write(b"PK\x03\x04")
            return real_save(obj, "/dev/full")
        f.write(b"PK\x03\x04")
        with open("/dev/full", "wb") as full:
            return real_save(obj, full)

    monkeypatch.setattr(torch, "save", save_until_the_disk_is_full)
    log, checkpoint = tmp_path / "log.csv", tmp_path / "run.pt"
    rc, _, err = run_main(capsys, ["--env", "FetchPush-v4", *TINY, "--precision", "fp32", "--vector", "sync",
                                   "--epochs", "3", "--log", str(log), "--save", str(checkpoint)])
    line = one_error_line(err)
    assert rc == 1 and "run.pt" in line and "intact" in line, err
    assert torch.load(checkpoint, weights_only=True)["training"]["epoch"] == 1
    assert [int(r["epoch"]) for r in read_csv(log)] == [1]
    assert sorted(os.listdir(tmp_path)) == ["log.csv", "run.pt"]


# ==================================================================================================
# Interrupts and processes: SIGPIPE, SIGINT, SIGTERM, SIGKILL, a dying env worker
# ==================================================================================================
MHRL = os.path.join(HERE, "mhrl.py")


def parent_of(pid: int):
    """(parent pid, state letter) of a process from /proc, or None once it has gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return int(fields[1]), fields[0]


def children_of(pid: int) -> list[int]:
    pids = [int(entry) for entry in os.listdir("/proc") if entry.isdigit()]
    return [child for child in pids if (parent_of(child) or (0,))[0] == pid]


def alive(pid: int) -> bool:
    found = parent_of(pid)
    return found is not None and found[1] != "Z"  # a zombie has ended; only its exit status is left


def within(seconds: float, condition) -> bool:
    deadline = time.monotonic() + seconds
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def start_long_run(folder, vector: str) -> subprocess.Popen:
    """python mhrl.py in its own process group (as a job in a terminal), for
    1000 epochs of FetchPush at the TINY schedule, logging run.csv and saving run.pt in folder."""
    return subprocess.Popen([sys.executable, MHRL, "--env", "FetchPush-v4", *TINY, "--precision", "fp32",
                             "--vector", vector, "--epochs", "1000", "--log", str(folder / "run.csv"),
                             "--save", str(folder / "run.pt")],
                            cwd=folder, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env={**os.environ, "PYTHONFAULTHANDLER": "1"},
                            # as from a terminal, even when pytest itself runs as a background job of a
                            # script, which starts with SIGINT ignored and would pass that on to the run
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def communicate_or_show_where_it_waits(process: subprocess.Popen, timeout: float) -> tuple[str, str]:
    """process.communicate(timeout), but a run still there at the end is sent SIGABRT, on which
    Python's faulthandler (PYTHONFAULTHANDLER, set by start_long_run) prints every thread's stack
    to stderr: the test fails with the line the run was waiting on, not only with a timeout."""
    try:
        return process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.kill(process.pid, signal.SIGABRT)
        _, err = process.communicate(timeout=30)
        raise AssertionError(f"the run was still there {timeout} s after the signal; its stacks:\n{err}") from None


def wait_for_first_epoch(process: subprocess.Popen, log) -> None:
    def logged():
        assert process.poll() is None, process.communicate()
        return log.exists() and len(read_csv(log)) >= 1
    assert within(120, logged), "the run logged no epoch in 120 s"


def end_process_group(process: subprocess.Popen, children: list[int]) -> None:
    """Cleanup after a failed test: kill what this test started and is still there."""
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    for pid in children:
        if alive(pid):
            os.kill(pid, signal.SIGKILL)


def test_a_reader_that_stops_reading_ends_the_run_quietly_with_exit_code_141(tmp_path):
    """`python mhrl.py ... | head -1`: no BrokenPipeError traceback, the exit status of SIGPIPE."""
    run = subprocess.Popen([sys.executable, os.path.join(HERE, "mhrl.py"), "--env", "PointMaze_Medium_Diverse_GR-v3",
                            *TINY, "--epochs", "200", "--cycles", "1", "--eval-episodes", "1"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path)
    assert run.stdout.readline().startswith(b"mhrl: PointMaze")
    run.stdout.close()  # as head does after its line
    _, err = run.communicate(timeout=300)
    assert run.returncode == 141 and err == b"", err.decode()


def test_an_async_env_worker_that_dies_ends_the_run_with_a_one_line_error_naming_it(tmp_path):
    """When an AsyncVectorEnv worker dies mid-run (here: SIGKILL), the run exits 1 with one line that
    names the process (not a traceback, not a hang, not mistaken for a closed stdout), its last
    checkpoint whole and no process left."""
    process, children = start_long_run(tmp_path, "async"), []
    try:
        wait_for_first_epoch(process, tmp_path / "run.csv")
        children = children_of(process.pid)
        workers = [pid for pid in children if "resource_tracker" not in open(f"/proc/{pid}/cmdline").read()]
        assert len(workers) == 2, children
        os.kill(workers[1], signal.SIGKILL)
        _, err = communicate_or_show_where_it_waits(process, timeout=60)
        assert process.returncode == 1, err
        assert f"env worker process {workers[1]} ended" in one_error_line(err) and "intact" in err, err
        assert within(5, lambda: not any(alive(pid) for pid in children)), [parent_of(pid) for pid in children]
    finally:
        end_process_group(process, children)
    assert torch.load(tmp_path / "run.pt", weights_only=True)["training"]["epoch"] >= 1


# The run of a machine without POSIX-only modules: mhrl's own `import fcntl` fails (the standard library's
# subprocess and multiprocessing, which need it on Linux only, are imported first), os.sched_getaffinity
# is gone, ctypes loads no library (no prctl), and multiprocessing starts processes by spawn, as on
# macOS and Windows. The script's top level runs again in every spawned worker.
PORTABILITY_SCRIPT = """
import ctypes, multiprocessing, os, subprocess, sys
import gymnasium_robotics, torch  # they load their own libraries
sys.modules["fcntl"] = None  # import fcntl: ImportError
del os.sched_getaffinity
def no_library(*args, **kwargs):
    raise OSError("no libc here")
ctypes.CDLL = no_library
sys.path.insert(0, sys.argv[1])
import mhrl
if __name__ == "__main__":
    multiprocessing.set_start_method("spawn")
    sys.exit(mhrl.main(sys.argv[2:]))
"""


def test_mhrl_imports_and_trains_without_posix_only_modules_and_with_spawned_env_workers(tmp_path):
    """Windows has no fcntl and no prctl, and macOS and Windows start processes by spawn: a run there,
    its envs in spawned AsyncVectorEnv workers, trains, writes its files, resumes, and logs the numbers
    of an ordinary in-process sync run (the evaluation episodes run on the collection envs in both)."""
    vector = "async"
    script = tmp_path / "portable.py"
    script.write_text(PORTABILITY_SCRIPT)
    log, checkpoint = tmp_path / f"{vector}.csv", tmp_path / f"{vector}.pt"
    args = ["--env", "FetchPush-v4", *TINY, "--precision", "fp32", "--threads", "1", "--vector", vector]
    for extra in (["--epochs", "1", "--log", str(log), "--save", str(checkpoint)],
                  ["--resume", str(checkpoint), "--epochs", "2"]):
        done = subprocess.run([sys.executable, str(script), HERE, *args, *extra], capture_output=True, text=True,
                              cwd=tmp_path, timeout=300)
        assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    assert [int(row["epoch"]) for row in read_csv(log)] == [1, 2]
    assert sorted(os.listdir(tmp_path)) == sorted(["portable.py", log.name, checkpoint.name])  # no lock left
    reference = tmp_path / "reference" / "run.csv"
    assert mhrl.main([*args[:-1], "sync", "--epochs", "2", "--log", str(reference)]) == 0
    assert numbers(read_csv(log)) == numbers(read_csv(reference))


# SIGTERM's handler is the same in both vector modes: async, whose workers must end too, tests it.
INTERRUPTS = [("sync", signal.SIGINT), ("async", signal.SIGINT), ("async", signal.SIGTERM)]
# Planner diagnostics are float32 numpy means, which were seen to differ in the last bit between an
# interrupted-and-resumed run and an uninterrupted one; every other column must match exactly.
DIAGNOSTIC_COLUMNS = {"bound_gap", "subgoal_to_goal", "subgoal_to_achieved"}


def same_rows(rows, expected) -> bool:
    """Equal CSV rows, except that DIAGNOSTIC_COLUMNS need only agree to 1e-5."""
    def close(a, b):
        return a == b or bool(a and b and math.isclose(float(a), float(b), rel_tol=1e-5))

    def exact(row):
        return {k: v for k, v in row.items() if k not in DIAGNOSTIC_COLUMNS}
    return len(rows) == len(expected) and all(
        exact(a) == exact(b) and all(close(a.get(k), b.get(k)) for k in DIAGNOSTIC_COLUMNS)
        for a, b in zip(rows, expected))


def test_interrupted_runs_stop_cleanly_and_resume_as_if_never_interrupted(tmp_path, capsys):
    """Ctrl-C (SIGINT to the process group, as a terminal sends it) or SIGTERM (to the main process
    only, as batch systems and Ray do) in the middle of a run, with each vector env (INTERRUPTS, run
    side by side to save time): exit code 130 or 143, one line on stderr from all the run's processes
    together and no traceback, every env process gone within 5 s, the checkpoint loadable and the
    log its prefix, no temporary or lock file left; resumed, the run logs the same rows (timings
    aside) as one never interrupted."""
    runs = {}  # (vector, signal) -> (folder, process, its children)
    try:
        for vector, signum in INTERRUPTS:
            folder = tmp_path / f"{vector}-{signum.name}"
            folder.mkdir()
            runs[vector, signum] = folder, start_long_run(folder, vector), []
        for (vector, signum), (folder, process, children) in runs.items():
            wait_for_first_epoch(process, folder / "run.csv")
            children += children_of(process.pid)
            # async: two env workers, and the resource tracker of the spawn start method
            assert len(children) == (0 if vector == "sync" else 3), (vector, children)
            if signum == signal.SIGINT:
                os.killpg(process.pid, signum)
            else:
                os.kill(process.pid, signum)
        for (vector, signum), (folder, process, children) in runs.items():
            _, err = communicate_or_show_where_it_waits(process, timeout=60)
            assert process.returncode == 128 + signum, (vector, err)
            assert signum.name in one_error_line(err) and "intact" in err, (vector, err)
            assert within(5, lambda: not any(alive(pid) for pid in children)), [parent_of(pid) for pid in children]
    finally:
        for _, process, children in runs.values():
            end_process_group(process, children)

    uninterrupted = {}  # epochs -> rows of a run never interrupted
    for (vector, signum), (folder, _, _) in runs.items():
        log, checkpoint = folder / "run.csv", folder / "run.pt"
        state = torch.load(checkpoint, weights_only=True)
        saved = numbers([{k: "" if v is None else str(v) for k, v in row.items()}  # as csv writes them
                         for row in state["training"]["log_rows"]])
        epochs = state["training"]["epoch"] + 1
        assert epochs >= 2 and numbers(read_csv(log)) in (saved, saved[:-1]), vector
        assert sorted(os.listdir(folder)) == ["run.csv", "run.pt"], vector
        # One thread, as the uninterrupted run below: a resume does not keep --threads, and at two threads
        # the matrix products sum in another order (rows were seen to differ in the eighth digit).
        rc, _, err = run_main(capsys, ["--resume", str(checkpoint), "--epochs", str(epochs), "--vector", "sync",
                                       "--threads", "1"])
        assert rc == 0, err
        if epochs not in uninterrupted:
            reference = tmp_path / f"uninterrupted-{epochs}.csv"
            rc, _, err = run_main(capsys, ["--env", "FetchPush-v4", *TINY, "--precision", "fp32", "--vector", "sync",
                                           "--epochs", str(epochs), "--log", str(reference)])
            assert rc == 0, err
            uninterrupted[epochs] = numbers(read_csv(reference))
        assert same_rows(numbers(read_csv(log)), uninterrupted[epochs]), (vector, signum.name)


def test_a_run_holds_its_files_while_it_runs_and_killed_outright_leaves_no_process_behind(tmp_path, capsys):
    """While a run trains, another run may not write its --save or --log (not even with --overwrite)
    nor resume its checkpoint: one line says the file is in use. SIGKILL to its main process (no
    chance to clean up) leaves no env worker process alive and no lock held: the checkpoint resumes."""
    log, checkpoint = tmp_path / "run.csv", tmp_path / "run.pt"
    process, children = start_long_run(tmp_path, "async"), []
    try:
        wait_for_first_epoch(process, log)
        for args in (["--save", str(checkpoint), "--log", str(tmp_path / "other.csv"), "--overwrite"],
                     ["--log", str(log), "--save", str(tmp_path / "other.pt"), "--overwrite"],
                     ["--resume", str(checkpoint), "--epochs", "2000"]):
            rc, _, err = run_main(capsys, ["--env", "FetchPush-v4", *TINY, "--precision", "fp32", "--vector", "sync",
                                           "--epochs", "1", *args])
            assert rc == 2 and "in use" in one_error_line(err), err
        children = children_of(process.pid)
        assert len(children) == 3, children  # two env workers and the resource tracker
        os.kill(process.pid, signal.SIGKILL)
        process.wait(timeout=10)
        assert within(5, lambda: not any(alive(pid) for pid in children)), [parent_of(pid) for pid in children]
    finally:
        end_process_group(process, children)
    epoch = torch.load(checkpoint, weights_only=True)["training"]["epoch"]
    rc, _, err = run_main(capsys, ["--resume", str(checkpoint), "--epochs", str(epoch + 1), "--vector", "sync"])
    assert rc == 0, err
    assert [int(r["epoch"]) for r in read_csv(log)] == list(range(1, epoch + 2))


# ==================================================================================================
# Precision: bf16 products, fp32 geometry
# ==================================================================================================
def every_linear(agent):
    """(Sequential, index, layer) for every Linear layer of the agent's networks."""
    return [(block, i, layer) for name in agent.NETWORKS for block in getattr(agent, name).modules()
            if isinstance(block, torch.nn.Sequential) for i, layer in enumerate(block)
            if isinstance(layer, torch.nn.Linear)]


def test_fp32_precision_changes_no_layer_and_no_number():
    info = env_info()
    agent = make_agent(0, info)
    twin = copy.deepcopy(agent)
    mhrl.use_matmul_precision(agent, "fp32")
    assert all(type(layer) is torch.nn.Linear for _, _, layer in every_linear(agent))
    batch, triplets = synthetic_batch(info, 64, seed=1)
    losses, twin_losses = agent.update(batch, triplets), twin.update(batch, triplets)
    assert all(torch.equal(losses[k], twin_losses[k]) for k in losses)
    assert all(torch.equal(p, q) for n in agent.NETWORKS
               for p, q in zip(getattr(agent, n).parameters(), getattr(twin, n).parameters()))


def test_bf16_rounds_only_hidden_products_and_keeps_heads_distances_losses_and_adam_fp32():
    info = env_info()
    agent = make_agent(0, info)
    reference = copy.deepcopy(agent)
    mhrl.use_matmul_precision(agent, "bf16")
    for block, i, layer in every_linear(agent):  # a LayerNorm follows: bf16; an output layer: fp32
        followed_by_norm = i + 1 < len(block) and isinstance(block[i + 1], torch.nn.LayerNorm)
        assert type(layer) is (mhrl.BF16Linear if followed_by_norm else mhrl.FP32Linear)
    products = []
    hook = torch.nn.modules.module.register_module_forward_hook(
        lambda module, inputs, output: products.append((type(module), output.dtype))
        if isinstance(module, torch.nn.Linear) else None)
    try:
        batch, triplets = synthetic_batch(info, 64, seed=1)
        losses = agent.update(batch, triplets)
    finally:
        hook.remove()
    assert {dtype for kind, dtype in products if kind is mhrl.BF16Linear} == {torch.bfloat16}
    assert {dtype for kind, dtype in products if kind is mhrl.FP32Linear} == {torch.float32}
    assert all(v.dtype == torch.float32 for v in losses.values())
    for optimiser in agent.optimisers.values():
        for state in optimiser.state.values():
            assert state["exp_avg"].dtype == state["exp_avg_sq"].dtype == torch.float32
    assert all(p.dtype == torch.float32 for n in agent.NETWORKS for p in getattr(agent, n).parameters())
    # Heads and distances are fp32 numbers, not bf16 ones in fp32 clothing: most of their values are
    # not representable in bf16 (8 significant bits), which bf16-rounded outputs would all be.
    state = agent.state_norm(batch["state"])
    z = agent.critic.encode_goal(state, agent.goal_norm(batch["goal"]))
    phi, h = agent.critic.heads(z)
    distance = agent.critic.latent_distance(z.flip(0), z)
    for value in (phi, h, distance):
        assert value.dtype == torch.float32
        assert (value != value.bfloat16().float()).float().mean() > 0.5
    # The same maths: one update from the same weights gives the fp32 losses up to bf16 rounding.
    reference_losses = reference.update(batch, triplets)
    for key in reference_losses:
        assert torch.allclose(losses[key], reference_losses[key], rtol=0.03, atol=1e-3), key


def test_auto_precision_is_bf16_where_the_cpu_has_bf16_products_that_pay_for_the_batch(tmp_path):
    amd = tmp_path / "amd"
    amd.write_text("processor\t: 0\nflags\t\t: fpu sse sse2 avx avx2 fma\n")
    sapphire = tmp_path / "sapphire"
    sapphire.write_text("processor\t: 0\nflags\t\t: fpu avx2 avx512f avx512_bf16 amx_tile amx_int8 amx_bf16\n")
    zen4 = tmp_path / "zen4"
    zen4.write_text("processor\t: 0\nflags\t\t: fpu avx2 avx512f avx512_bf16 avx512_vnni\n")
    cpus = (amd, sapphire, zen4, tmp_path / "missing")  # missing: not Linux, no detection
    assert [mhrl.cpu_has_amx_bf16(str(cpu)) for cpu in cpus] == [False, True, False, False]
    # Where bf16 is not emulated (the warning's test): AMX or AVX512-BF16, not AVX2 alone.
    assert [mhrl.cpu_has_bf16_products(str(cpu)) for cpu in cpus] == [False, True, True, False]
    # The rule: AMX at every batch, AVX512-BF16 from batch 256 (the laptop preset's; the authors' 1024).
    for batch, expected in [(128, ["fp32", "bf16", "fp32", "fp32"]), (255, ["fp32", "bf16", "fp32", "fp32"]),
                            (256, ["fp32", "bf16", "bf16", "fp32"]), (1024, ["fp32", "bf16", "bf16", "fp32"])]:
        assert [mhrl.resolve_precision("auto", batch, mhrl.cpu_flags(str(cpu))) for cpu in cpus] == expected, batch
    for cpu in cpus:  # a precision given outright is kept, whatever the CPU
        for given in ["fp32", "bf16"]:
            assert mhrl.resolve_precision(given, 1024, mhrl.cpu_flags(str(cpu))) == given
    # The run's settings decide it: on Zen 4 the paper and laptop presets resolve to bf16, a batch of 64 to fp32.
    for flags, expected in [(["--env", "FetchPush-v4"], "bf16"),
                            (["--env", "PointMaze_Medium_Diverse_GR-v3", "--preset", "laptop"], "bf16"),
                            (["--env", "FetchPush-v4", "--batch-size", "64"], "fp32")]:
        s = mhrl.apply_preset(*mhrl.parse_args(flags))
        assert s.precision == "auto"
        assert mhrl.resolve_precision(s.precision, s.batch_size, mhrl.cpu_flags(str(zen4))) == expected, flags


def test_the_log_and_checkpoint_record_the_precision_used_and_a_resume_keeps_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(mhrl, "cpu_flags", lambda cpuinfo="/proc/cpuinfo": {"avx2"})  # auto: fp32; bf16: the warning
    log, checkpoint = tmp_path / "run.csv", tmp_path / "run.pt"
    rc, out, _ = run_main(capsys, ["--env", "PointMaze_Medium_Diverse_GR-v3", "--epochs", "1", *TINY,
                                   "--log", str(log), "--save", str(checkpoint)])
    assert rc == 0 and "fp32 products" in out
    assert read_csv(log)[0]["precision"] == "fp32"
    assert torch.load(checkpoint, weights_only=True)["settings"]["precision"] == "fp32"
    log2, checkpoint2 = tmp_path / "bf16.csv", tmp_path / "bf16.pt"
    rc, out, _ = run_main(capsys, ["--env", "PointMaze_Medium_Diverse_GR-v3", "--epochs", "1", *TINY,
                                   "--precision", "bf16", "--log", str(log2), "--save", str(checkpoint2)])
    assert rc == 0 and "bf16 products" in out
    rc, out, err = run_main(capsys, ["--resume", str(checkpoint2), "--epochs", "2"])
    assert rc == 0 and "without AMX-BF16 or AVX512-BF16 run about 50x slower" in err
    assert "--precision fp32 to switch" in err
    assert [row["precision"] for row in read_csv(log2)] == ["bf16", "bf16"]


# ==================================================================================================
# Presets, progress and --minutes
# ==================================================================================================
def test_a_preset_fills_the_schedule_flags_not_given_and_the_log_and_checkpoint_record_it(tmp_path, capsys,
                                                                                          monkeypatch):
    monkeypatch.setitem(mhrl.PRESETS, "laptop", TINY_PRESET)
    log, checkpoint = tmp_path / "run.csv", tmp_path / "run.pt"
    rc, out, _ = run_main(capsys, ["--env", "PointMaze_Medium_Diverse_GR-v3", "--preset", "laptop", "--updates", "4",
                                   "--epochs", "1", "--hidden", "32", "--threads", "1", "--precision", "fp32",
                                   "--log", str(log), "--save", str(checkpoint)])
    assert UPDATES != 4  # the given --updates differs from the preset's, so that it shows it wins
    assert rc == 0 and "laptop preset" in out
    assert f"{CYCLES} cycles x ({EPISODES} episodes, 4 updates of {BATCH})" in out
    row = read_csv(log)[0]
    assert row["preset"] == "laptop" and int(row["updates"]) == CYCLES * 4
    assert int(row["env_steps"]) == CYCLES * EPISODES * 600  # 600 steps an episode
    saved = torch.load(checkpoint, weights_only=True)["settings"]
    assert (saved["preset"], saved["cycles"], saved["updates"], saved["batch_size"]) == ("laptop", CYCLES, 4, BATCH)
    assert saved["lr"] == mhrl.Settings().lr and saved["hidden"] == 32  # the maths is the flags', not the preset's
    rc, _, err = run_main(capsys, ["--resume", str(checkpoint), "--preset", "paper"])
    assert rc == 2 and "--preset differs from the run being resumed" in err
    rc, _, _ = run_main(capsys, ["--resume", str(checkpoint), "--epochs", "2"])  # keeps the run's schedule
    assert rc == 0 and [(r["preset"], int(r["updates"])) for r in read_csv(log)] == [("laptop", CYCLES * 4),
                                                                                    ("laptop", 2 * CYCLES * 4)]
    rc, _, err = run_main(capsys, ["--env", "FetchPush-v4", "--preset", "laptop", "--epochs", "1"])
    assert rc == 2 and err.count("\n") == 1 and "--preset laptop has schedules for PointMaze, not for 'FetchPush-v4'" in err


def test_the_presets_set_only_schedule_flags_the_same_ones_for_every_env_family_and_paper_is_the_defaults():
    schedule = {"cycles", "episodes", "updates", "batch_size", "eval_episodes", "vector"}
    assert mhrl.PRESET_SETTINGS == schedule  # never a setting of the method's maths
    assert mhrl.apply_preset(mhrl.Settings(preset="paper"), set()) == mhrl.Settings(preset="paper")
    for name, families in mhrl.PRESETS.items():
        for family, values in families.items():
            assert set(values) == schedule, (name, family)
            env = {"Fetch": "FetchPush-v4", "PointMaze": "PointMaze_Medium_Diverse_GR-v3"}[family]
            s = mhrl.apply_preset(mhrl.Settings(env=env, preset=name), {"updates"})
            mhrl.check_settings(s)
            assert s.updates == mhrl.Settings().updates  # given: not the preset's
            assert all(getattr(s, k) == v for k, v in values.items() if k != "updates")


def test_minutes_stops_at_the_first_epoch_end_after_the_limit_and_a_resume_trains_on(tmp_path, capsys):
    log, checkpoint = tmp_path / "run.csv", tmp_path / "run.pt"
    args = ["--env", "FetchPush-v4", "--epochs", "5", *TINY, "--log", str(log),
            "--save", str(checkpoint)]
    rc, out, _ = run_main(capsys, args + ["--minutes", "0.0001"])  # 6 ms: over after the first epoch
    assert rc == 0 and "stopping after epoch 1: --minutes 0.0001 reached" in out
    assert len(read_csv(log)) == 1
    assert torch.load(checkpoint, weights_only=True)["training"]["epoch"] == 1
    rc, out, _ = run_main(capsys, ["--resume", str(checkpoint), "--minutes", "0.0001"])
    assert rc == 0 and [row["epoch"] for row in read_csv(log)] == ["1", "2"]
    rc, out, _ = run_main(capsys, ["--resume", str(checkpoint)])  # no limit given: to --epochs
    assert rc == 0 and [row["epoch"] for row in read_csv(log)] == ["1", "2", "3", "4", "5"]


class FakeClock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self):
        return self.now


def test_progress_off_a_terminal_is_a_plain_line_at_most_once_a_minute_with_cycle_rate_losses_and_etas(
        capsys, monkeypatch):
    clock = FakeClock()
    monkeypatch.setattr(mhrl.time, "perf_counter", clock)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: False, raising=False)
    trainer = type("FakeTrainer", (), {})()
    trainer.s = tiny_settings(env="FetchPush-v4", epochs=3, cycles=4, updates=10)
    trainer.epoch, trainer.updates, trainer.env_steps, trainer.wall_seconds = 0, 0, 0, 0.0
    progress = mhrl.Progress(trainer)
    capsys.readouterr()
    lines = []
    for cycle in range(1, 5):  # 25 s a cycle: a line after the first, then only once 60 s have passed
        clock.now += 25
        trainer.updates += 10
        trainer.env_steps += 100
        # loss sums over the epoch's updates so far: the line shows their means
        progress.cycle_done(cycle, {"critic_loss": torch.tensor(0.125 * 10 * cycle),
                                    "worker_loss": torch.tensor(2.5 * 10 * cycle)})
        lines += [line for line in capsys.readouterr().out.splitlines() if line]
    assert len(lines) == 2 and not any("\r" in line for line in lines)
    first, second = lines
    # After cycle 1 of 4 in 25 s: 75 s left in the epoch, then 2 more epochs of 100 s each.
    assert "epoch 1/3 cycle 1/4" in first and "env steps 100" in first and "0.4 updates/s" in first
    assert "critic 0.125" in first and "worker 2.5" in first
    assert "epoch ETA 1m15s" in first and "run ETA 4m35s" in first
    assert "cycle 4/4" in second and "epoch ETA 0m00s" in second and "run ETA 3m20s" in second


def test_progress_on_a_terminal_is_a_tqdm_bar_of_the_epochs_cycles_and_epoch_lines_stay_above_it(
        capsys, monkeypatch):
    pytest.importorskip("tqdm")

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    terminal = Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    trainer = type("FakeTrainer", (), {})()
    trainer.s = tiny_settings(env="FetchPush-v4", epochs=3, cycles=4, updates=10)
    trainer.epoch, trainer.updates, trainer.env_steps, trainer.wall_seconds = 0, 0, 0, 0.0
    progress = mhrl.Progress(trainer)
    assert progress.bar is not None and progress.bar.total == 4
    for cycle in range(1, 3):
        trainer.updates += 10
        progress.cycle_done(cycle, {"critic_loss": torch.tensor(1.0 * cycle)})
    assert progress.bar.n == 2 and "epoch 1/3" in terminal.getvalue() and "critic 0.1" in terminal.getvalue()
    row = {"epoch": 1, "env_steps": 200, "success_rate": 0.5, "critic_loss": 0.1, "epoch_seconds": 2.0,
           "collect_seconds": 1.0, "update_seconds": 0.5, "eval_seconds": 0.5}
    progress.epoch_done(row)
    assert "epoch   1/3 | env steps       200 | success 0.500" in capsys.readouterr().out  # on stdout, not the bar's
    progress.out_of_time()
    assert progress.bar.n == 0  # the next epoch's bar starts empty
    progress.bar.close()


def test_minutes_counts_the_training_clock_the_log_reports_not_the_time_between_epochs(capsys, monkeypatch):
    # A resumed run (90 s logged before) given --minutes 1: it stops once its own epochs add 60 s of
    # wall_seconds, however long the checkpoint writes between them take, so that the log (which
    # results/run.py and results/laptop_targets.py read) always shows the budget spent.
    clock = FakeClock()
    monkeypatch.setattr(mhrl.time, "perf_counter", clock)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: False, raising=False)
    trainer = type("FakeTrainer", (), {})()
    trainer.s = tiny_settings(epochs=10, minutes=1.0)
    trainer.epoch, trainer.updates, trainer.env_steps, trainer.wall_seconds = 3, 0, 0, 90.0
    progress = mhrl.Progress(trainer)
    stops = []
    for _ in range(3):  # epochs of 25 s of training, each followed by 20 s of writing files
        trainer.epoch, trainer.wall_seconds = trainer.epoch + 1, trainer.wall_seconds + 25
        clock.now += 45
        stops.append(progress.out_of_time())
    assert stops == [False, False, True]  # 50 s logged after two epochs (90 s of clock), 75 s after three
    assert "stopping after epoch 6: --minutes 1 reached (1.2 min)" in capsys.readouterr().out


# ==================================================================================================
# The command line and bad input: one line on stderr, exit code 2 (1 for a run that fails)
# ==================================================================================================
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
FLOAT_FLAGS = ["--" + f.name.replace("_", "-") for f in dataclasses.fields(mhrl.Settings) if "float" in str(f.type)]
BAD_INPUTS += [([flag, value], None, flag) for flag in FLOAT_FLAGS for value in ["nan", "inf"]]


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
        return value * float("nan") if len(calls) > CYCLES * UPDATES else value  # the updates of epoch 1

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


def change(*keys, to=None, drop=False, shrink=False):
    """A function that changes state[keys[0]][keys[1]]...: deletes it, sets it, or cuts a tensor to one row."""
    def apply(state):
        for key in keys[:-1]:
            state = state[key]
        if drop:
            del state[keys[-1]]
        elif shrink:
            state[keys[-1]] = state[keys[-1]][:1]
        else:
            state[keys[-1]] = to
    return apply


def first_critic_weight(state):
    return next(iter(state["agent"]["networks"]["critic"]))


DAMAGED_CHECKPOINTS = [  # (flag, change, words the message must hold)
    ("--eval", change("agent", "networks", "critic", drop=True), "critic"),
    ("--resume", change("agent", "networks", "critic", drop=True), "critic"),
    ("--eval", change("training", drop=True), "training"),
    ("--resume", change("training", "buffer", drop=True), "buffer"),
    ("--resume", change("training", "epoch", to="one"), "epoch"),
    ("--eval", change("agent", "normalisers", "state", "sum", to=torch.zeros(3, dtype=torch.float64)), "sum"),
    ("--resume", change("training", "buffer", "data", "state", to=torch.zeros(2, 51, 3)), "state"),
    ("--eval", lambda s: change("agent", "networks", "critic", first_critic_weight(s), shrink=True)(s), "critic"),
    ("--resume", lambda s: change("agent", "networks", "critic", first_critic_weight(s), shrink=True)(s), "critic"),
    ("--eval", change("settings", "hops", to=0), "--hops"),
    ("--resume", change("settings", "lr", to=float("nan")), "--lr"),
    ("--resume", change("settings", "agent", to="deep"), "agent"),
    ("--eval", change("settings", "hidden", to="wide"), "hidden"),
]


@pytest.mark.parametrize("flag, damage, message", DAMAGED_CHECKPOINTS,
                         ids=[f"{flag}-{i}-{message}" for i, (flag, _, message) in enumerate(DAMAGED_CHECKPOINTS)])
def test_a_damaged_checkpoint_gives_one_line_error_and_exit_code_2(tmp_path, capsys, finished_run, flag, damage,
                                                                   message):
    """A file in the checkpoint format with a part missing, a tensor of the wrong shape, or settings
    the command line would refuse, is refused with one line naming the file and the part."""
    state = torch.load(finished_run[0], weights_only=True)
    damage(state)
    torch.save(state, tmp_path / "damaged.pt")
    more = ["--epochs", "2", "--log", str(tmp_path / "damaged.csv")] if flag == "--resume" else []
    rc, _, err = run_main(capsys, [flag, str(tmp_path / "damaged.pt"), "--threads", "1", *more])
    line = one_error_line(err)
    assert rc == 2 and line.startswith("mhrl.py: error: ") and "damaged.pt" in line and message in line, err
    assert not (tmp_path / "damaged.csv").exists()


# ==================================================================================================
# Agent files
# ==================================================================================================
def states_and_goals(trainer, n=8):
    """n real (observation, desired goal) pairs of the trainer's env, from resets of seeds 0..n-1."""
    observations = [trainer.env.reset(seed=seed)[0] for seed in range(n)]
    return tuple(np.stack([o[k] for o in observations]).astype(np.float32) for k in ("observation", "desired_goal"))


def test_an_agent_file_is_small_loads_with_weights_only_and_acts_exactly_as_its_checkpoint(tmp_path, capsys,
                                                                                         finished_run):
    checkpoint = str(finished_run[0])
    rc, out, _ = run_main(capsys, ["--export-agent", checkpoint, str(tmp_path / "agent.pt")])
    assert rc == 0 and "agent.pt" in out
    saved = torch.load(tmp_path / "agent.pt", weights_only=True)
    assert saved["format"] == "mhrl-agent" and set(saved["training"]) == {"epoch", "env_steps", "updates", "log_rows"}
    assert set(saved["agent"]) == {"networks", "normalisers"}  # no optimisers, and below no targets
    assert set(saved["agent"]["networks"]) == {"critic", "worker", "planner", "decoder"}
    assert saved["settings"]["save"] == saved["settings"]["log"] == ""  # not the training machine's paths
    assert saved["provenance"] == torch.load(checkpoint, weights_only=True)["provenance"]  # the code that trained it
    from_checkpoint, from_agent = mhrl.load_trained(checkpoint), mhrl.load_trained(str(tmp_path / "agent.pt"))
    try:
        state, goal = states_and_goals(from_checkpoint)
        assert torch.equal(from_checkpoint.agent.plan(state, goal), from_agent.agent.plan(state, goal))
        assert np.array_equal(from_checkpoint.agent.act(state, goal), from_agent.agent.act(state, goal))
        assert from_agent.epoch == from_checkpoint.epoch == 1
    finally:
        from_checkpoint.close(), from_agent.close()
    lines = [run_main(capsys, ["--eval", path, "--eval-episodes", "4", "--threads", "1"])[1]
             for path in (checkpoint, str(tmp_path / "agent.pt"))]
    assert lines[0] == lines[1] and "success rate" in lines[0]
    # At the authors' widths (256) a hierarchy's agent file stays under 3 MB; its checkpoint does not.
    s, _ = mhrl.parse_args(["--env", "FetchPush-v4", "--precision", "fp32"])
    trainer = mhrl.Trainer(s)
    try:
        agent_file, full = io.BytesIO(), io.BytesIO()
        torch.save(mhrl.agent_file_of(trainer.state_dict()), agent_file)
        torch.save(trainer.agent.state_dict(), full)
    finally:
        trainer.close()
    assert len(agent_file.getvalue()) < 3e6 < len(full.getvalue())


def test_a_run_writes_its_agent_file_each_epoch_as_the_export_of_its_checkpoint_and_guards_it(tmp_path, capsys):
    run = ["--env", "PointMaze_Medium_Diverse_GR-v3", *TINY, "--precision", "fp32", "--epochs", "1"]
    paths = [str(tmp_path / name) for name in ("run.pt", "agent.pt", "export.pt")]
    assert run_main(capsys, [*run, "--save", paths[0], "--save-agent", paths[1]])[0] == 0
    assert run_main(capsys, ["--export-agent", paths[0], paths[2]])[0] == 0
    written, exported = (torch.load(p, weights_only=True) for p in paths[1:])
    for network in written["agent"]["networks"]:
        for key, value in written["agent"]["networks"][network].items():
            assert torch.equal(value, exported["agent"]["networks"][network][key]), (network, key)
    assert written["training"] == exported["training"] and written["settings"] == exported["settings"]
    # A resume rewrites its own agent file; a fresh run refuses one that exists, and one that is its --save.
    assert run_main(capsys, ["--resume", paths[0], "--epochs", "2"])[0] == 0
    assert torch.load(paths[1], weights_only=True)["training"]["epoch"] == 2
    rc, _, err = run_main(capsys, [*run, "--save-agent", paths[1]])
    assert rc == 2 and "--save-agent" in one_error_line(err) and "already exists" in err
    rc, _, err = run_main(capsys, [*run, "--save", str(tmp_path / "same.pt"), "--save-agent", str(tmp_path / "same.pt")])
    assert rc == 2 and "same file" in one_error_line(err)


BAD_AGENT_FILES = [  # (what to write, the flag, words the one-line refusal must hold)
    (lambda agent: {"weights": torch.zeros(3)}, "--eval", "not an mhrl checkpoint or agent file"),
    (lambda agent: b"\x80not a torch file", "--eval", "cannot read"),
    (lambda agent: agent | {"version": 99}, "--eval", "agent file of version 99"),
    (lambda agent: change("agent", "networks", "planner", drop=True)(agent) or agent, "--eval", "planner"),
    (lambda agent: agent, "--resume", "is an agent file"),
]


@pytest.mark.parametrize("write, flag, message", BAD_AGENT_FILES, ids=[m for _, _, m in BAD_AGENT_FILES])
def test_a_damaged_or_foreign_agent_file_is_refused_with_one_line(tmp_path, capsys, finished_run, write, flag,
                                                                  message):
    assert mhrl.main(["--export-agent", str(finished_run[0]), str(tmp_path / "agent.pt")]) == 0
    capsys.readouterr()
    content = write(torch.load(tmp_path / "agent.pt", weights_only=True))
    if isinstance(content, bytes):
        (tmp_path / "bad.pt").write_bytes(content)
    else:
        torch.save(content, tmp_path / "bad.pt")
    more = {"--eval": ["--eval-episodes", "2"], "--resume": ["--epochs", "2", "--log", str(tmp_path / "r.csv")]}[flag]
    rc, _, err = run_main(capsys, [flag, str(tmp_path / "bad.pt"), *more, "--threads", "1"])
    line = one_error_line(err)
    assert rc == 2 and "bad.pt" in line and message in line, err


# ==================================================================================================
# tutorial.md quotes mhrl.py exactly; this file's maths part is what `-m maths` runs
# ==================================================================================================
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


def test_the_tutorials_copy_this_table_gives_each_pieces_lines_in_mhrl():
    """Each `| `name` | a–b |` row of "Copy this into your code" spans exactly the definition of name in
    mhrl.py (from its first decorator to its last line), and the line it names is the labelled one."""
    import ast
    with open(os.path.join(HERE, "mhrl.py")) as f:
        source = f.read()
    spans = {node.name: (min([node.lineno] + [d.lineno for d in node.decorator_list]), node.end_lineno)
             for node in ast.parse(source).body if isinstance(node, (ast.FunctionDef, ast.ClassDef))}
    with open(os.path.join(HERE, "tutorial.md")) as f:
        section = f.read().split("## Copy this into your code")[1].split("\n## ")[0]
    rows = re.findall(r"\| `(\w+)` \| (\d+)–(\d+) \|", section)
    assert len(rows) >= 10
    assert not [(name, a, b) for name, a, b in rows if spans.get(name) != (int(a), int(b))], \
        [(name, a, b, spans.get(name)) for name, a, b in rows if spans.get(name) != (int(a), int(b))]
    line = int(re.search(r"read above to learn it\.` \(line (\d+)\)", section).group(1))
    assert source.splitlines()[line - 1] == "# Everything below runs the method; read above to learn it."


def test_the_tutorials_copy_this_example_runs_and_its_assertions_hold():
    """The ```python example block of tutorial.md ("Copy this into your code") runs in a fresh Python
    process next to mhrl.py and exits cleanly: its imports from mhrl exist with the signatures it uses,
    and its own assertions (shapes, no gradient into the frozen nets, J <= the direct Q of Eq. 9) hold."""
    with open(os.path.join(HERE, "tutorial.md")) as f:
        examples = re.findall(r"^```python example[ \t]*\n(.*?)^```[ \t]*$", f.read(), flags=re.S | re.M)
    assert len(examples) == 1, f"tutorial.md has {len(examples)} ```python example blocks; it should have one"
    env = dict(os.environ, OMP_NUM_THREADS="1")  # tiny matrices: one thread is fastest, on a shared machine too
    run = subprocess.run([sys.executable, "-c", examples[0]], cwd=HERE, env=env, capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, f"the tutorial's example exited with {run.returncode}:\n{run.stderr}"


def test_every_test_of_the_maths_part_is_marked_maths_and_no_other_is():
    """`pytest -m maths` runs exactly Part I: each test between its banner and Part II's carries @maths,
    and no test after it does (a plumbing test marked maths would slow the fast part down)."""
    with open(__file__) as f:
        lines = f.read().splitlines()
    part_1, part_2 = (next(number for number, line in enumerate(lines, 1) if line.startswith(f"# PART {part}."))
                      for part in ("I", "II"))
    tests = {name: value for name, value in globals().items() if name.startswith("test_") and callable(value)}
    assert len(tests) > 60
    wrongly = [name for name, test in tests.items()
               if (part_1 < test.__code__.co_firstlineno < part_2)
               != any(mark.name == "maths" for mark in getattr(test, "pytestmark", []))]
    assert not wrongly, f"marked maths but not in Part I, or in Part I but not marked: {wrongly}"


# ==================================================================================================
# The agent learns
# ==================================================================================================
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
                "--batch-size", "256", "--rho", "0.2", "--eval-episodes", "20", "--threads", "1", "--seed", "1",
                "--precision", "fp32"]  # the numbers above, on any CPU (auto would be bf16 on AMX)


def test_agent_learns_to_reach_goals_in_a_small_maze(tmp_path, capsys):
    """18000 env steps on PointMaze_UMaze-v3 take the success rate from chance (0%) to at least 40%."""
    rc, _, err = run_main(capsys, [*LEARNING_RUN, "--log", str(tmp_path / "learn.csv")])
    assert rc == 0, err
    success = [float(row["success_rate"]) for row in read_csv(tmp_path / "learn.csv")]
    assert success[-1] >= 0.4, f"success rate per epoch {success}: the agent did not learn"
