"""The paper's Fig. 9: snapshots of one episode of a trained hierarchy, rendered, with the final goal
(red), the first waypoint D(z_w^(1)) (orange) and the refined second one D(z_w^(2)) (blue), which is
the subgoal the worker acts on (2 hops).

    python results/fig9/fig9.py AGENT.pt OUT.png [--seed 0] [--snapshots 3]

The episode is the env's reset with --seed, played deterministically. The snapshots are at equal
thirds (for 3) of the steps until the goal is first reached, or of the whole episode if it is not.
Acting is in fp32 whatever precision the agent trained in: on a CPU without bf16 products in
hardware bf16 would be emulated, ~50x slower, and a picture should not take half an hour. Prints
the steps shown, whether the episode succeeded, and the code of the agent and of this script.
"""
from __future__ import annotations

import argparse
import os
import sys

import matplotlib

matplotlib.use("Agg")  # files only, no screen
import matplotlib.pyplot as plt
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "results", "agents"))
import mhrl  # noqa: E402
import video  # noqa: E402  (the markers and the camera of results/agents/video.py)

WAYPOINT_RGBA = [np.array([1.0, 0.55, 0.0, 0.8]), video.SUBGOAL_RGBA]  # hop 1, hop 2 (the worker's subgoal)


def episode_with_waypoints(trainer: "mhrl.Trainer", env, seed: int) -> tuple[list, bool]:
    """The steps of one deterministic episode: (raw observation, goal, decoded waypoints per hop,
    action) at each step, and the step after which the goal was first reached (None: never). The
    worker acts on the last waypoint (Alg. 3)."""
    import torch
    agent, s, steps, reached = trainer.agent, trainer.s, [], None
    obs, _ = env.reset(seed=seed)
    with torch.no_grad():
        for t in range(trainer.info.horizon):
            raw_state, raw_goal = obs["observation"][None], obs["desired_goal"][None]
            latent, subgoal = mhrl.refine_waypoints(agent.critic, agent.worker, agent.planner, agent.decoder,
                                                    agent.state_norm(raw_state), agent.goal_norm(raw_goal), s.hops,
                                                    agent.quadrant(raw_state))
            decoded = [agent.goal_norm.denormalise(agent.decoder(z))[0].numpy() for z in latent[1:]]
            action = agent.act(raw_state, raw_goal, subgoal=subgoal)[0] * trainer.info.max_action
            steps.append((raw_state, raw_goal, decoded, action))
            obs, _, _, _, info = env.step(action)
            if reached is None and info[trainer.info.success_key]:
                reached = t + 1
    return steps, reached


def render_with_markers(filming: "video.Filming", env, step: tuple) -> np.ndarray:
    raw_state, raw_goal, decoded, _ = step
    viewer = filming.renderer._get_viewer(render_mode="rgb_array")
    env_id = filming.agent.info.env_id
    viewer.add_marker(**video.goal_marker(env_id, raw_goal[0], video.GOAL_RGBA))
    for waypoint, rgba in zip(decoded, WAYPOINT_RGBA[-len(decoded):]):
        viewer.add_marker(**video.goal_marker(env_id, waypoint, rgba))
    return env.render()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("agent", help="an agent file or checkpoint of a hierarchy")
    parser.add_argument("out", help="the picture (.png)")
    parser.add_argument("--seed", type=int, default=0, help="the episode: the env's reset seed")
    parser.add_argument("--snapshots", type=int, default=3)
    args = parser.parse_args()
    try:
        video.choose_offscreen_gl()
        trainer = mhrl.load_trained(args.agent, precision="fp32", threads=1)
    except mhrl.UsageError as error:
        raise SystemExit(f"fig9.py: error: {error}")
    if not trainer.agent.hierarchical:
        raise SystemExit(f"fig9.py: error: '{args.agent}' is a flat agent: it has no waypoints to show")
    gym = mhrl.import_gymnasium()
    env = gym.make(trainer.info.env_id, render_mode="rgb_array")
    try:
        filming = video.Filming(trainer.agent, env)  # its camera: the video's
        steps, reached = episode_with_waypoints(trainer, env, args.seed)
        shown = [round(i * (reached or len(steps)) / args.snapshots) for i in range(args.snapshots)]
        # The episode again, with the same actions (MuJoCo is deterministic), rendered at the shown steps.
        frames = []
        env.reset(seed=args.seed)
        for t, step in enumerate(steps[:shown[-1] + 1]):
            if t in shown:
                frames.append(render_with_markers(filming, env, step))
            env.step(step[3])
    finally:
        env.close()
        trainer.close()
    figure, axes = plt.subplots(1, len(frames), figsize=(3.2 * len(frames), 3.5))
    for ax, frame, t in zip(np.atleast_1d(axes), frames, shown):
        ax.imshow(frame)
        ax.set_title(f"step {t}", fontsize=10)
        ax.axis("off")
    outcome = f"goal reached at step {reached}" if reached else f"goal not reached in {len(steps)} steps"
    figure.suptitle(f"{trainer.info.env_id}, the episode of reset seed {args.seed}: {outcome}\n"
                    "goal (red), waypoint 1 (orange), waypoint 2 = the worker's subgoal (blue)", fontsize=9)
    figure.tight_layout()
    figure.savefig(args.out, dpi=110)
    code = mhrl.load_checkpoint(args.agent)["provenance"]["code_sha256"]
    print(f"{args.out}: steps {shown}, {outcome}; agent trained by {code}, drawn by "
          f"{mhrl.code_provenance()['code_sha256']}, acting in fp32")
    return 0


if __name__ == "__main__":
    sys.exit(main())
