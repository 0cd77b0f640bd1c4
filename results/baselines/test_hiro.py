"""results/baselines/hiro.py: the goal transition, the low-level reward, the off-policy correction,
and HIRO + Freeze."""
from __future__ import annotations

import csv
import os
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn as nn

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import hiro  # noqa: E402
import mhrl  # noqa: E402  (hiro.py put the repository's root on the path)


@pytest.fixture(autouse=True)
def torch_threads_kept():
    """hiro.main sets torch's thread count for its process; give the tests after these theirs back."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def test_the_goal_transition_keeps_the_point_aimed_at_fixed_along_a_path():
    rng = np.random.default_rng(0)
    path = rng.normal(size=(12, 6)).cumsum(0)  # s_0 .. s_11 on the subgoal slice
    g = rng.normal(size=6)
    aimed = path[0] + g
    for s, s_next in zip(path[:-1], path[1:]):
        g = hiro.goal_transition(s, g, s_next)
        assert np.allclose(s_next + g, aimed)
    assert not np.allclose(g, rng.normal(size=6) * 0)  # g itself moves: only s + g is fixed


def test_the_low_level_reward_is_zero_exactly_when_the_subgoal_is_reached():
    s, g = np.array([[0.1, 0.2], [1.0, -1.0]]), np.array([[0.3, -0.2], [0.5, 0.5]])
    assert np.array_equal(hiro.low_level_reward(s, g, s + g), np.zeros(2))
    missed = hiro.low_level_reward(s, g, s + g + np.array([[1e-3, 0.0], [0.0, -0.4]]))
    assert np.all(missed < 0) and np.allclose(missed, [-1e-3, -0.4])


class LinearWorker(nn.Module):
    """A known low-level policy: a = W g (the state is ignored), so the likelihood of stored actions
    is largest for the subgoal that made them."""

    def __init__(self, k: int, action_dim: int):
        super().__init__()
        self.weight = torch.randn(action_dim, k, generator=torch.Generator().manual_seed(1))

    def forward(self, state, goal):
        return goal @ self.weight.T


def actions_of(worker, observations, slices, subgoal):
    """The c actions the worker takes for subgoal g_0, the subgoal carried along the path by h."""
    carried = subgoal[:, None] + slices[:, :1] - slices[:, :-1]  # g_i = g_0 + s_0 - s_i
    return worker(observations, carried)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_the_off_policy_correction_keeps_the_subgoal_that_makes_the_stored_actions_most_likely(precision):
    B, c, k, A, S = 16, 10, 2, 3, 5
    generator = torch.Generator().manual_seed(0)
    worker = LinearWorker(k, A)
    observations = torch.randn(B, c, S, generator=generator)
    slices = torch.randn(B, c + 1, k, generator=generator).cumsum(1) * 0.1
    proposed = torch.rand(B, k, generator=generator) * 2 - 1
    low, high = -np.ones(k, np.float32) * 5, np.ones(k, np.float32) * 5
    # The actions came from the proposed subgoal: the correction keeps it (index 0).
    kept, index = hiro.correct_subgoals(worker, observations, slices, actions_of(worker, observations, slices, proposed),
                                        proposed, np.random.default_rng(0), 8, 0.5, low, high, precision)
    assert torch.equal(index, torch.zeros(B, dtype=torch.long)) and torch.allclose(kept, proposed)
    # They came from s_{t+c} - s_t (the worker reached where it went): that candidate (index 1) wins.
    delta = slices[:, -1] - slices[:, 0]
    kept, index = hiro.correct_subgoals(worker, observations, slices, actions_of(worker, observations, slices, delta),
                                        proposed, np.random.default_rng(0), 8, 0.5, low, high, precision)
    assert torch.equal(index, torch.ones(B, dtype=torch.long)) and torch.allclose(kept, delta)
    # They came from a third subgoal: the candidate kept is the one whose actions are nearest to them.
    third = delta + 0.3
    actions = actions_of(worker, observations, slices, third)
    kept, index = hiro.correct_subgoals(worker, observations, slices, actions, proposed, np.random.default_rng(0), 8,
                                        0.5, low, high, precision)
    rng = np.random.default_rng(0)  # the same candidates, drawn again
    samples = delta.numpy()[:, None] + 0.5 * rng.standard_normal((B, 8, k))
    options = torch.from_numpy(np.clip(np.concatenate([proposed.numpy()[:, None], delta.numpy()[:, None], samples], 1),
                                       low, high).astype(np.float32))
    errors = torch.stack([((actions - actions_of(worker, observations, slices, options[:, j])) ** 2).sum((1, 2))
                          for j in range(10)], 1)
    if precision == "fp32":
        assert torch.equal(index, errors.argmin(1))
    else:  # bf16 rounds the predictions: the candidate kept is the nearest, or within rounding of it
        chosen = errors[torch.arange(B), index]
        assert torch.all(chosen <= errors.min(1).values * 1.05 + 1e-4) and (index == errors.argmin(1)).float().mean() > 0.8


TINY = dict(epochs=2, cycles=2, episodes=2, eval_episodes=2, batch_size=16, threads=1)


def test_freeze_trains_the_low_level_alone_first_and_then_leaves_it_unchanged():
    run = hiro.Hiro(hiro.HiroSettings(env="FetchReach-v4", worker="small", freeze=0.5, **TINY))
    try:
        snapshot = lambda net: [p.detach().clone() for p in net.parameters()]  # noqa: E731
        low0, high0 = snapshot(run.low.actor) + snapshot(run.low.critic), snapshot(run.high.actor)
        first = run.train_epoch()  # the first half of the env steps: pre-training
        low1, high1 = snapshot(run.low.actor) + snapshot(run.low.critic), snapshot(run.high.actor)
        second = run.train_epoch()
        low2, high2 = snapshot(run.low.actor) + snapshot(run.low.critic), snapshot(run.high.actor)
    finally:
        run.close()
    assert first["pretraining"] == 1 and second["pretraining"] == 0 and second["agent"] == "hiro_freeze"
    assert any(not torch.equal(a, b) for a, b in zip(low0, low1))  # pre-training moved the low level
    assert all(torch.equal(a, b) for a, b in zip(high0, high1))    # and not the high level
    assert all(torch.equal(a, b) for a, b in zip(low1, low2))      # then the low level is frozen
    assert any(not torch.equal(a, b) for a, b in zip(high1, high2))  # while the high level trains


def numbers(rows):  # a log's rows without the columns that time the run
    return [{k: v for k, v in row.items() if not k.endswith("_seconds")} for row in rows]


def read_rows(path):
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def test_a_run_resumed_from_its_checkpoint_logs_what_the_run_in_one_go_logs(tmp_path):
    tiny = ["--env", "FetchReach-v4", "--worker", "small", "--cycles", "1", "--episodes", "2",
            "--eval-episodes", "2", "--batch-size", "16", "--freeze", "0.5"]  # the resume crosses Freeze's switch
    whole, part = tmp_path / "whole", tmp_path / "part"
    assert hiro.main([*tiny, "--epochs", "2", "--log", f"{whole}.csv", "--save", f"{whole}.pt"]) == 0
    assert hiro.main([*tiny, "--epochs", "1", "--log", f"{part}.csv", "--save", f"{part}.pt"]) == 0
    assert hiro.main(["--resume", f"{part}.pt", "--epochs", "2", "--log", f"{part}.csv"]) == 0
    rows = read_rows(f"{whole}.csv")
    assert [row["epoch"] for row in rows] == ["1", "2"] and [row["pretraining"] for row in rows] == ["1", "0"]
    assert numbers(read_rows(f"{part}.csv")) == numbers(rows)
    assert rows[0]["code_sha256"] == mhrl.code_provenance(hiro.__file__)["code_sha256"]
    assert rows[0]["mhrl_sha256"] == mhrl.code_provenance()["code_sha256"]
    state = torch.load(f"{part}.pt", weights_only=True)
    assert state["epoch"] == 2 and state["env_steps"] == 2 * 2 * 50  # the checkpoint moved on with the resume
    # A resume keeps the run's settings; a file that is not a checkpoint is refused, each in one line.
    for argv, message in [(["--resume", f"{part}.pt", "--seed", "1"], "--seed cannot be given"),
                          (["--resume", f"{whole}.csv"], "cannot read checkpoint")]:
        try:
            hiro.main(argv)
        except SystemExit as stop:
            assert str(stop).startswith("hiro.py: error: ") and message in str(stop), stop
        else:
            raise AssertionError(f"{argv} was taken")


class Reach1D(gym.Env):
    """The trivial task: a point on [-1, 1] moves by 0.25 a per step; the goal is a point of [-1, 1],
    reached within 0.1. One subgoal (10 steps) can reach any goal; the zero action succeeds when the
    start is already within 0.1 of the goal, about 1 episode in 10."""

    def __init__(self):
        box = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.observation_space = gym.spaces.Dict(observation=box, achieved_goal=box, desired_goal=box)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def observe(self):
        return {"observation": self.x.copy(), "achieved_goal": self.x.copy(), "desired_goal": self.g.copy()}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.g = self.np_random.uniform(-1, 1, (2, 1)).astype(np.float32)
        return self.observe(), {}

    def compute_reward(self, achieved, goal, info):
        return -(np.abs(np.asarray(achieved) - goal)[..., 0] > 0.1).astype(np.float64)

    def step(self, action):
        self.x = np.clip(self.x + 0.25 * np.clip(action, -1, 1), -1, 1).astype(np.float32)
        reached = bool(abs(self.x[0] - self.g[0]) <= 0.1)
        return self.observe(), float(reached) - 1.0, False, False, {"is_success": float(reached)}


def test_a_tiny_run_learns_a_one_dimensional_reach_far_above_chance(monkeypatch):
    """HIRO as it is (TD3 at both levels, the correction, c = 10), capable worker, dense reward, on
    Reach1D: 2,400 env steps take it from chance (about 0.1) to at least 0.5 success over 50
    evaluation episodes. (Seeds 0-3 reached 0.88-1.0 by then, 2026-12-21.)"""
    gym.register("Reach1D-v0", entry_point=Reach1D, max_episode_steps=30)
    monkeypatch.setitem(hiro.SUBGOAL_SPACES, "Reach1D", (slice(0, 1), 2.0))  # 10 steps move at most 2.5
    torch.set_num_threads(1)  # as hiro.py --threads 1 runs
    run = hiro.Hiro(hiro.HiroSettings(env="Reach1D-v0", worker="capable", reward="dense", epochs=5, cycles=4,
                                      episodes=4, eval_episodes=50, seed=0))
    try:
        success = [run.train_epoch()["success_rate"] for _ in range(5)]
    finally:
        run.close()
        del gym.registry["Reach1D-v0"]
    assert success[0] <= 0.2 and success[-1] >= 0.5, success
