"""results/agents/video.py: the markers sit where the goal and the subgoal the worker acts on are,
filming changes no action, and a one-episode video has a frame per step (or is skipped, saying why)."""
from __future__ import annotations

import os
import sys
import types

import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import video  # noqa: E402
import mhrl  # noqa: E402  (video.py put the repository's root on the path)

TINY = ["--cycles", "2", "--episodes", "2", "--updates", "3", "--batch-size", "16", "--eval-episodes", "2",
        "--hidden", "16", "--threads", "1"]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A finished one-epoch FetchPush hierarchy."""
    path = tmp_path_factory.mktemp("video") / "run.pt"
    assert mhrl.main(["--env", "FetchPush-v4", *TINY, "--precision", "fp32", "--vector", "sync", "--epochs", "1",
                      "--save", str(path)]) == 0
    return path


def states_and_goals(trainer, n):
    observations = [trainer.env.reset(seed=seed)[0] for seed in range(n)]
    return tuple(np.stack([o[k] for o in observations]).astype(np.float32) for k in ("observation", "desired_goal"))


class RecordingViewer:
    def __init__(self):
        self.added, self.cam = [], types.SimpleNamespace(distance=0.0, azimuth=0.0, elevation=0.0, lookat=np.zeros(3))

    def add_marker(self, **marker):
        self.added.append(marker)


class StubRenderedEnv:
    """What Filming touches of a rendered env: its renderer's viewer and render()."""
    def __init__(self):
        self.viewer = RecordingViewer()
        self.unwrapped = types.SimpleNamespace(mujoco_renderer=types.SimpleNamespace(
            _get_viewer=lambda render_mode: self.viewer))

    def render(self):
        return np.zeros((4, 4, 3), np.uint8)


def test_the_subgoal_marker_is_at_the_decoded_subgoals_coordinates_and_shows_the_one_held(checkpoint):
    trainer = mhrl.load_trained(str(checkpoint))
    try:
        agent, env = trainer.agent, StubRenderedEnv()
        filming = video.Filming(agent, env)
        state, goal = states_and_goals(trainer, 1)
        action = filming.act(state, goal)
        assert np.array_equal(action, agent.act(state, goal))  # filming changes no action
        goal_marker, subgoal_marker = env.viewer.added
        decoded = agent.goal_norm.denormalise(agent.plan(state, goal))[0].numpy()  # env units (metres)
        assert np.allclose(subgoal_marker["pos"], decoded[:3]) and np.allclose(goal_marker["pos"], goal[0, :3])
        assert not np.allclose(decoded[:3], goal[0, :3])  # so the two could not be confused
        assert not np.array_equal(subgoal_marker["rgba"], goal_marker["rgba"])
        # With --replan-every K the worker acts on a subgoal planned earlier: the marker shows that one.
        held = agent.plan(*states_and_goals(trainer, 2))[1:]
        filming.act(state, goal, subgoal=held)
        assert np.allclose(env.viewer.added[3]["pos"], agent.goal_norm.denormalise(held)[0, :3].numpy())
        assert len(filming.frames) == 2
    finally:
        trainer.close()
    maze = video.goal_marker("PointMaze_Medium_Diverse_GR-v3", np.array([1.5, -2.0]), video.SUBGOAL_RGBA)
    assert maze["pos"][:2].tolist() == [1.5, -2.0]
    hand = video.goal_marker("HandManipulateEggRotate-v1", np.array([1.0, 0.9, 0.2, 1.0, 0.0, 0.0, 0.0]),
                             video.SUBGOAL_RGBA)
    assert np.allclose(hand["mat"], np.eye(3).ravel()) and hand["pos"].tolist() == [1.0, 0.9, 0.2]


def test_a_one_episode_video_renders_a_frame_per_step_or_is_skipped_with_why(tmp_path, capsys, checkpoint):
    pytest.importorskip("imageio")
    import imageio.v2 as imageio
    rc = video.main([str(checkpoint), str(tmp_path / "episode.gif"), "--episodes", "1"])
    out, err = capsys.readouterr()
    if rc == 2 and ("OpenGL" in err or "rendering failed" in err):
        pytest.skip(err.strip())
    assert rc == 0 and "over 1 episodes, fp32 products" in out, err
    frames = imageio.mimread(tmp_path / "episode.gif")
    assert len(frames) == 50 and frames[0].shape == (240, 240, 3)  # FetchPush: 50 steps, half of 480 x 480
    assert len({frame.tobytes() for frame in frames}) > 1  # the arm moves
    for args, message in [([str(tmp_path / "episode.avi")], ".mp4 or .gif"),
                          ([str(tmp_path / "e.gif"), "--episodes", "0"], "at least 1")]:
        assert video.main([str(checkpoint), *args]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], lines
    assert video.main([str(tmp_path / "missing.pt"), str(tmp_path / "e.gif")]) == 2
    assert "does not exist" in capsys.readouterr().err
