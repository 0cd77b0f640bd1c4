#!/usr/bin/env python
"""A trained agent's worker alone, as an edge device runs it, in one ONNX file: the paper's split,
in which the planner, decoder and critic stay elsewhere and send the worker its subgoals.

    python results/agents/export_worker.py results/agents/pointmaze_hier.pt worker.onnx

The file takes the raw observation and the goal in the env's units (a hierarchy's device is sent
the decoded subgoal) and gives the raw action; the normalisers and the quadrant routing are inside.
The export is checked in onnxruntime against the agent's own action on a real observation. Needs
onnx, onnxscript and onnxruntime (results/requirements.txt).
"""
from __future__ import annotations

import contextlib
import io
import logging
import os
import sys
import warnings

import numpy as np
import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
import mhrl  # noqa: E402


class StandaloneWorker(nn.Module):
    """pi_ll as a device runs it: raw observation (B, S) and goal (B, G) in, raw action (B, A) out, the
    normalisers and the quadrant routing inside: Agent.act without noise, times max_action. A
    hierarchy's worker is sent subgoals D(z_w^(N)) in the env's goal units and normalises them without
    the clips, as Agent.act passes them unclamped; a flat one is sent the goal, clipped as usual."""

    def __init__(self, agent: mhrl.Agent):
        super().__init__()
        self.worker, self.state_norm, self.goal_norm = agent.worker, agent.state_norm, agent.goal_norm
        self.routes, self.gets_subgoals = agent.s.worker == "quadrants", agent.hierarchical
        self.max_action = agent.info.max_action

    def forward(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        quadrant = mhrl.quadrant_of(observation) if self.routes else None
        goal = self.goal_norm.unclipped(goal) if self.gets_subgoals else self.goal_norm(goal)
        return self.worker(self.state_norm(observation), goal, quadrant) * self.max_action


def export_worker(checkpoint: str, out: str) -> int:
    """The worker of a checkpoint or agent file as one ONNX file, checked in onnxruntime
    against the agent's own action on a real observation."""
    try:
        import onnxruntime
        import onnxscript  # noqa: F401  (torch.onnx's exporter needs onnx and onnxscript)
    except ImportError as error:
        raise mhrl.UsageError(f"the export needs onnx, onnxscript and onnxruntime, and {error.name} is missing: "
                         "pip install -r results/requirements.txt") from None
    trainer = mhrl.load_trained(checkpoint, precision="fp32", threads=1)  # a device computes in fp32
    try:
        agent, info = trainer.agent, trainer.info
        obs, _ = trainer.env.reset(seed=0)
        observation, final_goal = (obs[k][None].astype(np.float32) for k in ("observation", "desired_goal"))
        with torch.no_grad():  # what the device is sent: a hierarchy's subgoal in the env's units, or the goal
            goal = (agent.goal_norm.denormalise(agent.plan(observation, final_goal)) if agent.hierarchical
                    else torch.from_numpy(final_goal))
            expected = agent.act(observation, final_goal) * info.max_action
        exporter_log, batch = logging.getLogger("torch.onnx"), torch.export.Dim("batch")
        level, exporter_log.level = exporter_log.level, logging.ERROR  # its notes on ops this model lacks
        try:
            with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():  # the exporter's progress
                warnings.simplefilter("ignore")
                torch.onnx.export(StandaloneWorker(agent).eval(), (torch.from_numpy(observation), goal), out,
                                  input_names=["observation", "goal"], output_names=["action"], dynamo=True,
                                  dynamic_shapes=({0: batch}, {0: batch}), external_data=False)
        except OSError as error:
            raise mhrl.UsageError(f"cannot write '{out}' ({mhrl.describe(error)})") from None
        finally:
            exporter_log.setLevel(level)
        runtime = onnxruntime.InferenceSession(out, providers=["CPUExecutionProvider"])
        difference = np.abs(runtime.run(None, {"observation": observation, "goal": goal.numpy()})[0] - expected).max()
    finally:
        trainer.close()
    print(f"{out}: the {agent.s.worker} worker of {checkpoint} ({info.env_id}), "
          f"{sum(p.numel() for p in agent.worker.parameters())} parameters, {os.path.getsize(out) / 1024:.1f} kB\n"
          f"  inputs: observation (B, {info.state_dim}) and goal (B, {info.goal_dim}), float32 in the env's units"
          + (" (the goal: the subgoal the planner sends)" if agent.hierarchical else "")
          + f"; output: action (B, {info.action_dim}) in [-{info.max_action:g}, {info.max_action:g}]\n"
          f"  onnxruntime against the agent's own action on a real observation: largest difference {difference:.1e}")
    return 0


def main(argv: list[str] | None = None) -> int:
    import argparse
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "))
    parser.add_argument("agent", help="an agent file or checkpoint")
    parser.add_argument("out", help="the ONNX file")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    try:
        return export_worker(args.agent, args.out)
    except mhrl.UsageError as error:
        print(f"export_worker.py: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
