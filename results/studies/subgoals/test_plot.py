"""results/studies/subgoals/plot.py: the wall geometry behind the subgoal statistics (Fig. 9), the push
frame of the FetchPush subgoal figure, and the files their tables are kept in."""
from __future__ import annotations

import csv
import os
import subprocess
import sys

import gymnasium as gym
import gymnasium_robotics
import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import plot  # noqa: E402
import mhrl  # noqa: E402  (plot puts the repository on sys.path)

gym.register_envs(gymnasium_robotics)


@pytest.fixture(scope="module")
def maze():
    env = gym.make("PointMaze_Medium_Diverse_GR-v3")
    yield env.unwrapped.maze
    env.close()


def free_cells_across_a_wall(maze):
    """Two free cells of one row with a wall cell between them, and a free neighbour of the first."""
    grid = np.array([[1 if c == 1 else 0 for c in row] for row in maze.maze_map])
    for i, row in enumerate(grid):
        for j in range(1, len(row) - 1):
            wall_between_free_cells = row[j] == 1 and row[j - 1] == 0 and row[j + 1] == 0
            free_neighbours = [(k, j - 1) for k in (i - 1, i + 1) if grid[k, j - 1] == 0]  # above or below the left one
            if wall_between_free_cells and free_neighbours:
                return [maze.cell_rowcol_to_xy(np.array(c)) for c in [(i, j - 1), (i, j + 1), free_neighbours[0]]]
    raise AssertionError("no wall between two free cells in this maze")


def test_a_segment_through_a_wall_is_blocked_and_one_between_neighbouring_free_cells_is_not(maze):
    left, right, neighbour = free_cells_across_a_wall(maze)
    assert not plot.wall_cell(maze, left) and plot.wall_cell(maze, (left + right) / 2)
    assert plot.blocked(maze, left, right) and plot.blocked(maze, right, left)
    assert not plot.blocked(maze, left, neighbour)
    assert plot.wall_cell(maze, np.array([1e3, 0.0]))  # outside the maze counts as wall


def test_a_subgoal_at_the_goal_behind_a_wall_is_never_reachable_and_one_beside_the_agent_always(maze):
    left, right, neighbour = free_cells_across_a_wall(maze)
    steps = 5
    path = np.repeat(left[None], steps + 1, axis=0)
    at_goal = {"path": path, "goal": right, "success": False, "waypoints": np.repeat(right[None, None], steps, 0)}
    beside = dict(at_goal, waypoints=np.repeat(neighbour[None, None], steps, 0))
    for episode, reachable in [(at_goal, 0.0), (beside, 1.0)]:
        measured = plot.wall_statistics(maze, [episode])
        assert measured["goal_behind_wall"] == 1.0 and measured["steps"] == steps
        assert measured["subgoal_reachable_when_goal_behind_wall"] == reachable
        assert measured["waypoints_in_walls"] == 0.0 and 0.0 < measured["map_in_walls"] < 1.0


def test_the_push_frame_puts_the_object_at_0_the_goal_straight_ahead_and_left_at_positive_across():
    """FetchPush subgoal figure: the frame of a step follows its own push, whatever its direction."""
    rng = np.random.default_rng(0)
    achieved = np.column_stack([rng.uniform(1.0, 1.5, 50), rng.uniform(0.5, 1.0, 50), np.full(50, 0.425)])
    heading = rng.uniform(-np.pi, np.pi, 50)
    distance = rng.uniform(0.06, 0.3, 50)
    direction = np.column_stack([np.cos(heading), np.sin(heading), np.zeros(50)])
    goal = achieved + distance[:, None] * direction
    goal[:10] = achieved[:10] + 0.04 * direction[:10]  # already within the success threshold: left out
    left = np.column_stack([-np.sin(heading), np.cos(heading), np.zeros(50)])  # 90 degrees anticlockwise
    point = achieved + 0.5 * (goal - achieved) + 0.1 * left + np.array([0.0, 0.0, -0.2])
    framed = plot.push_frame(goal, achieved, point=point, object=achieved)
    assert len(framed["goal"]) == 40
    np.testing.assert_allclose(framed["goal"], np.column_stack([distance[10:], np.zeros((40, 2))]), atol=1e-9)
    np.testing.assert_allclose(framed["object"], np.zeros((40, 3)), atol=1e-9)
    np.testing.assert_allclose(framed["point"], np.column_stack([distance[10:] / 2, np.full(40, 0.1), np.full(40, -0.2)]),
                               atol=1e-9)


# --- Where the FetchPush subgoals lie: its table is kept in a file, with the codes that made it ---
@pytest.fixture
def two_torch_threads():
    """For one test, torch's thread count as a two-core user's process has it; restored afterwards."""
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(previous)


def threads_when_called(monkeypatch, module, name: str) -> list[int]:
    """The torch thread counts with which module.name is called."""
    seen, function = [], getattr(module, name)

    def recorded(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return function(*args, **kwargs)
    monkeypatch.setattr(module, name, recorded)
    return seen


def test_the_fetch_subgoal_table_is_kept_beside_its_figure_with_the_training_and_measuring_code(
        tmp_path, capsys, monkeypatch, two_torch_threads):
    checkpoint = str(tmp_path / "hier.pt")
    subprocess.run([sys.executable, os.path.join(plot.ROOT, "mhrl.py"), "--env", "FetchPush-v4", "--agent", "hier",
                    "--cycles", "1", "--episodes", "2", "--updates", "2", "--batch-size", "32", "--eval-episodes", "2",
                    "--epochs", "1", "--hidden", "16", "--threads", "1", "--vector", "sync", "--precision", "fp32",
                    "--save", checkpoint], check=True, capture_output=True)
    acting_threads = threads_when_called(monkeypatch, mhrl, "evaluate")
    plot.plot_fetch_subgoals([checkpoint], str(tmp_path / "subgoals.png"), n_episodes=2)
    assert acting_threads == [1]  # acts on one thread, as a run's collection does
    with open(tmp_path / "subgoals.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    trained_by = mhrl.load_checkpoint(checkpoint)["provenance"]["code_sha256"]
    assert [(r["checkpoint"], r["run_code"], r["study_code"], r["episodes"]) for r in rows] == \
        [("hier", trained_by, mhrl.code_provenance()["code_sha256"], "2")]
    assert 0 < int(rows[0]["steps"]) <= 2 * 50 and float(rows[0]["below_table_top"]) <= 1
    printed = capsys.readouterr().out
    assert "\n".join(plot.fetch_subgoal_table(rows)) in printed  # the printed table is the file's


def test_the_pointmaze_subgoal_statistics_are_kept_as_a_row_per_checkpoint_with_both_codes(
        tmp_path, monkeypatch, two_torch_threads):
    checkpoint, table = str(tmp_path / "maze.pt"), str(tmp_path / "subgoals.csv")
    subprocess.run([sys.executable, os.path.join(plot.ROOT, "mhrl.py"), "--env", "PointMaze_Medium_Diverse_GR-v3",
                    "--agent", "hier", "--cycles", "1", "--episodes", "2", "--updates", "2", "--batch-size", "32",
                    "--eval-episodes", "2", "--epochs", "1", "--hidden", "16", "--threads", "1", "--vector", "sync",
                    "--precision", "fp32", "--save", checkpoint], check=True, capture_output=True)
    acting_threads = threads_when_called(monkeypatch, plot, "subgoal_episode")
    for _ in range(2):  # measuring a checkpoint again replaces its row
        plot.plot_subgoals(checkpoint, str(tmp_path / "subgoals.png"), episodes=1, measure=2, table=table)
    assert acting_threads == [1] * 4  # one thread, as a run's collection acts (two threads beside runs: 12x slower)
    with open(table, newline="") as f:
        rows = list(csv.DictReader(f))
    trained_by = mhrl.load_checkpoint(checkpoint)["provenance"]["code_sha256"]
    assert [(r["checkpoint"], r["run_code"], r["study_code"], r["episodes"]) for r in rows] == \
        [("maze", trained_by, mhrl.code_provenance()["code_sha256"], "2")]
    assert 0 <= float(rows[0]["waypoints_in_walls"]) <= 1 and 0 < float(rows[0]["map_in_walls"]) < 1
