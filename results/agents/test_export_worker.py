"""results/agents/export_worker.py: the exported worker gives the agent's own actions in onnxruntime,
and a damaged agent file is refused with one line."""
from __future__ import annotations

import os
import sys

import numpy as np
import pytest
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import export_worker  # noqa: E402
import mhrl  # noqa: E402  (export_worker.py put the repository's root on the path)

TINY = ["--cycles", "2", "--episodes", "2", "--updates", "3", "--batch-size", "16", "--eval-episodes", "2",
        "--hidden", "16", "--threads", "1"]


@pytest.mark.parametrize("agent_kind, worker", [("hier", "small"), ("hier", "quadrants"), ("flat", "small")])
def test_the_exported_worker_gives_the_agents_actions_in_onnxruntime_on_real_states(tmp_path, capsys, agent_kind,
                                                                                     worker):
    """Raw observation and raw goal in, raw action out, normalisers and the quadrant routing inside.
    A hierarchy's device is sent the subgoal in the env's goal units, a flat one the goal.
    onnxruntime's actions are the agent's own (Agent.act, fp32) to 1e-5 on states of the env from 64
    resets, which visit all four quadrants of the maze."""
    import onnxruntime  # results/requirements.txt, which CI installs
    checkpoint, exported = tmp_path / "run.pt", tmp_path / "worker.onnx"
    assert mhrl.main(["--env", "PointMaze_Medium_Diverse_GR-v3", "--agent", agent_kind, "--worker", worker,
                      *TINY, "--epochs", "1", "--save", str(checkpoint)]) == 0
    capsys.readouterr()
    assert export_worker.main([str(checkpoint), str(exported)]) == 0
    out, err = capsys.readouterr()
    assert "largest difference" in out, err
    assert sorted(os.listdir(tmp_path)) == ["run.pt", "worker.onnx"]  # one file, its weights inside
    trainer = mhrl.load_trained(str(checkpoint), precision="fp32")
    try:
        resets = [trainer.env.reset(seed=seed)[0] for seed in range(64)]
        agent = trainer.agent
        state = np.stack([r["observation"] for r in resets]).astype(np.float32)
        goal = np.stack([r["desired_goal"] for r in resets]).astype(np.float32)
        expected = agent.act(state, goal) * trainer.info.max_action
        with torch.no_grad():
            sent = agent.goal_norm.denormalise(agent.plan(state, goal)).numpy() if agent_kind == "hier" else goal
    finally:
        trainer.close()
    assert len(set(mhrl.quadrant_of(state).tolist())) == 4
    runtime = onnxruntime.InferenceSession(str(exported), providers=["CPUExecutionProvider"])
    got = runtime.run(None, {"observation": state, "goal": sent})[0]
    assert got.shape == expected.shape and np.abs(got - expected).max() < 1e-5


def test_an_agent_file_without_its_normalisers_is_refused_with_one_line(tmp_path, capsys):
    pytest.importorskip("onnxruntime")
    checkpoint, agent = tmp_path / "run.pt", tmp_path / "agent.pt"
    assert mhrl.main(["--env", "FetchPush-v4", *TINY, "--precision", "fp32", "--vector", "sync", "--epochs", "1",
                      "--save", str(checkpoint), "--save-agent", str(agent)]) == 0
    damaged = torch.load(agent, weights_only=True)
    del damaged["agent"]["normalisers"]
    torch.save(damaged, tmp_path / "bad.pt")
    capsys.readouterr()
    assert export_worker.main([str(tmp_path / "bad.pt"), str(tmp_path / "w.onnx")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "bad.pt" in lines[0] and "normalisers" in lines[0], lines
    assert not os.path.exists(tmp_path / "w.onnx")
