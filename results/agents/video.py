#!/usr/bin/env python
"""A trained agent's evaluation episodes as a video: rendered off-screen, the goal (red) and, for a
hierarchy, the subgoal the worker is acting on (blue) marked in every frame.

    python results/agents/video.py results/agents/fetchpush_hier.pt push.gif          # 3 episodes
    python results/agents/video.py results/agents/pointmaze_hier.pt maze.mp4 --episodes 5

The episodes are the first ones `python mhrl.py --eval AGENT --seed S` plays, acted one env at a
time, in fp32 unless --precision is given (bf16 products pay only in batches). Needs imageio, and
imageio-ffmpeg for .mp4 (results/requirements.txt). Headless Linux renders with EGL or OSMesa,
whichever is there (or as MUJOCO_GL says).
"""
from __future__ import annotations

import contextlib
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
import mhrl  # noqa: E402

GOAL_RGBA, SUBGOAL_RGBA = np.array([0.9, 0.1, 0.1, 0.6]), np.array([0.1, 0.3, 1.0, 0.8])
# Cameras (distance, azimuth, elevation, look-at point): Fetch's closer than the env's own, over the
# table where the object moves; PointMaze Medium's from straight above. Others: the env's own.
TABLE_CAMERA = (1.1, 160.0, -45.0, (1.3, 0.75, 0.42))
VIDEO_CAMERAS = {"FetchPush": TABLE_CAMERA, "FetchPickAndPlace": TABLE_CAMERA,
                 "PointMaze_Medium": (10.5, 90.0, -90.0, (0.0, 0.0, 0.0))}


def choose_offscreen_gl() -> None:
    """MUJOCO_GL as the user set it; else, on Linux without a display, EGL, or OSMesa where EGL is
    missing (elsewhere Gymnasium's default, GLFW)."""
    if os.environ.get("MUJOCO_GL") or not sys.platform.startswith("linux") or os.environ.get("DISPLAY"):
        return
    import importlib
    for backend in ("egl", "osmesa"):
        with contextlib.suppress(Exception):
            importlib.import_module(f"mujoco.{backend}").GLContext(8, 8).free()
            os.environ["MUJOCO_GL"] = backend
            return
    raise mhrl.UsageError("no off-screen OpenGL here; install EGL (e.g. apt install libegl1) or OSMesa "
                     "(apt install libosmesa6), or set MUJOCO_GL")


def goal_marker(env_id: str, goal: np.ndarray, rgba: np.ndarray) -> dict:
    """A goal (or a decoded subgoal) in the env's goal coordinates as a MuJoCo marker: Fetch's object
    position, PointMaze's (x, y), the Hand's object pose (position and quaternion) as an egg-sized
    ellipsoid."""
    import mujoco
    if env_id.startswith("PointMaze"):
        # Above the walls (0.4 high): a waypoint may be decoded inside one, and should still show.
        return {"pos": np.array([goal[0], goal[1], 0.5]), "size": np.full(3, 0.15), "rgba": rgba,
                "type": mujoco.mjtGeom.mjGEOM_SPHERE, "label": ""}
    if env_id.startswith("HandManipulate"):
        rotation = np.zeros(9)
        mujoco.mju_quat2Mat(rotation, goal[3:7] / max(np.linalg.norm(goal[3:7]), 1e-8))
        return {"pos": goal[:3].copy(), "size": np.array([0.03, 0.03, 0.04]), "mat": rotation, "rgba": rgba,
                "type": mujoco.mjtGeom.mjGEOM_ELLIPSOID, "label": ""}
    return {"pos": goal[:3].copy(), "size": np.full(3, 0.025), "rgba": rgba,
            "type": mujoco.mjtGeom.mjGEOM_SPHERE, "label": ""}


class Filming:
    """The agent, acting as it does, with a frame of env 0 taken before each of its actions: the
    final goal and, for a hierarchy, the subgoal the worker is acting on (the one held, with
    --replan-every) as markers. The frames and each frame's markers are kept."""

    def __init__(self, agent: mhrl.Agent, env):
        self.agent, self.env, self.frames, self.markers = agent, env, [], []
        unwrapped = env.unwrapped
        self.renderer = getattr(unwrapped, "mujoco_renderer", None) or unwrapped.point_env.mujoco_renderer
        camera = next((c for prefix, c in VIDEO_CAMERAS.items() if agent.info.env_id.startswith(prefix)), None)
        if camera:
            view = self.renderer._get_viewer(render_mode="rgb_array").cam
            (view.distance, view.azimuth, view.elevation), view.lookat[:] = camera[:3], camera[3]

    def __getattr__(self, name):
        return getattr(self.agent, name)

    def act(self, raw_state, raw_goal, rng=None, subgoal=None):
        agent = self.agent
        if agent.hierarchical and subgoal is None:
            subgoal = agent.plan(raw_state, raw_goal)
        markers = [goal_marker(agent.info.env_id, raw_goal[0], GOAL_RGBA)]
        if agent.hierarchical:
            markers.append(goal_marker(agent.info.env_id, agent.goal_norm.denormalise(subgoal)[0].numpy(),
                                       SUBGOAL_RGBA))
        viewer = self.renderer._get_viewer(render_mode="rgb_array")
        for marker in markers:
            viewer.add_marker(**marker)
        self.frames.append(self.env.render())
        self.markers.append(markers)
        return agent.act(raw_state, raw_goal, rng, subgoal)


def record_video(trainer: mhrl.Trainer, path: str, n_episodes: int, rng: np.random.Generator) -> float:
    """n_episodes deterministic episodes, one after another in one rendered env, as
    evaluate plays them; written as .mp4 (full size) or .gif (half size). Returns their success rate."""
    if not path.lower().endswith((".mp4", ".gif")):
        raise mhrl.UsageError(f"'{path}' must end in .mp4 or .gif")
    try:
        import imageio.v2 as imageio
        if path.lower().endswith(".mp4"):
            import imageio_ffmpeg  # noqa: F401
    except ImportError as error:
        raise mhrl.UsageError(f"a video needs {error.name}: pip install -r results/requirements.txt") from None
    gym = mhrl.import_gymnasium()
    env = gym.make(trainer.info.env_id, render_mode="rgb_array")
    envs = gym.vector.SyncVectorEnv([lambda: env], autoreset_mode=gym.vector.AutoresetMode.DISABLED)
    try:
        filming = Filming(trainer.agent, env)
        success = mhrl.evaluate(filming, envs, trainer.info, n_episodes, rng)
    except mhrl.UsageError:
        raise
    except Exception as error:  # noqa: BLE001 - a GL context that fails only when first used
        raise mhrl.UsageError(f"rendering failed ({mhrl.describe(error)}); try MUJOCO_GL=egl or osmesa") from None
    finally:
        mhrl.close_envs(envs)
    frames = filming.frames if path.lower().endswith(".mp4") else [f[::2, ::2] for f in filming.frames]
    try:
        if path.lower().endswith(".mp4"):
            imageio.mimwrite(path, frames, fps=25, macro_block_size=1)
        else:
            imageio.mimwrite(path, frames, duration=40, loop=0)
    except OSError as error:
        raise mhrl.UsageError(f"cannot write '{path}' ({mhrl.describe(error)})") from None
    return success


def main(argv: list[str] | None = None) -> int:
    import argparse
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "))
    parser.add_argument("agent", help="an agent file or checkpoint")
    parser.add_argument("out", help="the video: .mp4 (full size) or .gif (half size)")
    parser.add_argument("--episodes", type=int, default=3, help="deterministic episodes, one after another [3]")
    parser.add_argument("--seed", type=int, default=0, help="the evaluation seed, as mhrl.py --eval's [0]")
    parser.add_argument("--precision", choices=["fp32", "bf16"], default="fp32", help="of the products [fp32]")
    parser.add_argument("--replan-every", type=int, help="a hierarchy: plan every K steps [the agent's own]")
    parser.add_argument("--plan-delay", type=int, help="a hierarchy: act on plans D steps old [the agent's own]")
    args = parser.parse_args(argv)
    changes = {k: v for k, v in (("replan_every", args.replan_every), ("plan_delay", args.plan_delay)) if v is not None}
    try:
        if args.episodes < 1:
            raise mhrl.UsageError(f"--episodes must be at least 1, got {args.episodes}")
        choose_offscreen_gl()  # before the env that renders is made
        trainer = mhrl.load_trained(args.agent, eval_episodes=args.episodes, seed=args.seed, precision=args.precision,
                                    threads=1, **changes)
        try:
            success = record_video(trainer, args.out, args.episodes, np.random.default_rng([args.seed, 2]))
        finally:
            trainer.close()
    except mhrl.UsageError as error:
        print(f"video.py: error: {error}", file=sys.stderr)
        return 2
    s = trainer.s
    print(f"{args.out}: {s.env} {s.agent} agent, {s.worker} worker, epoch {trainer.epoch}: success rate {success:.3f} "
          f"over {args.episodes} episodes, {s.precision} products")
    return 0


if __name__ == "__main__":
    sys.exit(main())
