"""Where the hierarchy's subgoals lie (the paper's Fig. 9), from trained checkpoints.

    python results/studies/subgoals/plot.py subgoals CHECKPOINT.pt OUT.png [--episodes 4 --measure 20 --table CSV]
    python results/studies/subgoals/plot.py fetch-subgoals OUT.png CHECKPOINT.pt ... [--episodes 50]

subgoals: top-down PointMaze with the walls, the agent's path and the decoded waypoints, and counts
over deterministic episodes of how often the worker's subgoal can be reached in a straight line where
the goal is behind a wall, and how many waypoints lie inside walls. fetch-subgoals: the worker's
subgoals on FetchPush in a frame that follows the push. Each keeps its rows in a CSV, with the code
that trained each checkpoint and the code that measured it (results/README.md, "Provenance").
"""
from __future__ import annotations

import argparse
import csv
import os
import signal
import sys

import matplotlib

matplotlib.use("Agg")  # files only, no screen
import matplotlib.pyplot as plt
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(HERE)))  # the repository, with mhrl.py
sys.path.insert(0, ROOT)  # mhrl is imported where it is used: the geometry needs no torch


def wall_cell(maze, point: np.ndarray) -> bool:
    """Whether an (x, y) point of a PointMaze lies in a wall cell (or outside the maze)."""
    i, j = maze.cell_xy_to_rowcol(point)
    inside = 0 <= i < len(maze.maze_map) and 0 <= j < len(maze.maze_map[0])
    return not inside or maze.maze_map[i][j] == 1


def blocked(maze, start: np.ndarray, end: np.ndarray, samples: int = 64) -> bool:
    """Whether the straight segment from start to end passes through a wall cell."""
    return any(wall_cell(maze, start + f * (end - start)) for f in np.linspace(0.0, 1.0, samples))


def subgoal_episode(trainer, seed: int) -> dict:
    """One deterministic episode of a hierarchical agent: the path, the goal, and at every step the
    decoded waypoints D(z_w^(1)), ..., D(z_w^(N)) (the last one is the worker's goal, Alg. 3)."""
    import torch
    import mhrl

    agent, env, s = trainer.agent, trainer.env, trainer.s
    obs, _ = env.reset(seed=seed)
    path, waypoints = [obs["achieved_goal"].copy()], []
    with torch.no_grad():
        for _ in range(trainer.info.horizon):
            raw_state, raw_goal = obs["observation"][None], obs["desired_goal"][None]
            state, goal = agent.state_norm(raw_state), agent.goal_norm(raw_goal)
            latent, _ = mhrl.refine_waypoints(agent.critic, agent.worker, agent.planner, agent.decoder,
                                              state, goal, s.hops, agent.quadrant(raw_state))
            decoded = [agent.goal_norm.denormalise(agent.decoder(z)) for z in latent[1:]]
            waypoints.append(np.concatenate([d.numpy() for d in decoded]))
            obs, _, _, _, info = env.step(agent.act(raw_state, raw_goal)[0] * trainer.info.max_action)
            path.append(obs["achieved_goal"].copy())
    return {"path": np.array(path), "goal": obs["desired_goal"].copy(), "waypoints": np.array(waypoints),
            "success": bool(info[trainer.info.success_key])}


def wall_statistics(maze, episodes: list[dict]) -> dict:
    """Over every step: when the straight line to the goal crosses a wall, how often is the worker's
    subgoal D(z_w^(N)) reachable in a straight line (a subgoal at the goal never is), and how often does
    a decoded waypoint lie inside a wall (against the share of the map that is wall)."""
    behind_wall = reachable = steps = in_wall = points = 0
    for episode in episodes:
        for agent_xy, waypoints in zip(episode["path"][:-1], episode["waypoints"]):
            steps += 1
            points += len(waypoints)
            in_wall += sum(wall_cell(maze, w) for w in waypoints)
            if blocked(maze, agent_xy, episode["goal"]):
                behind_wall += 1
                reachable += not blocked(maze, agent_xy, waypoints[-1])
    cells = [cell == 1 for row in maze.maze_map for cell in row]  # a uniform point of the map: in a wall this often
    return {"episodes": len(episodes), "success": np.mean([e["success"] for e in episodes]), "steps": steps,
            "map_in_walls": float(np.mean(cells)),
            "goal_behind_wall": behind_wall / steps, "subgoal_reachable_when_goal_behind_wall":
            reachable / behind_wall if behind_wall else float("nan"), "waypoints_in_walls": in_wall / points}


def draw_maze(axis, maze) -> None:
    scale = maze.maze_size_scaling
    for i, row in enumerate(maze.maze_map):
        for j, cell in enumerate(row):
            if cell == 1:
                x, y = maze.cell_rowcol_to_xy(np.array([i, j]))
                axis.add_patch(plt.Rectangle((x - scale / 2, y - scale / 2), scale, scale, color="0.35"))
    axis.set_aspect("equal")
    axis.set_xlim(-maze.x_map_center, maze.x_map_center)
    axis.set_ylim(-maze.y_map_center, maze.y_map_center)
    axis.set_xticks([])
    axis.set_yticks([])


def codes(state: dict) -> dict:
    """A measurement's provenance columns: the code that trained the checkpoint (its own record) and
    the mhrl.py that measured it (results/README.md, "Provenance")."""
    import mhrl
    return {"run_code": state.get("provenance", {}).get("code_sha256", ""),
            "study_code": mhrl.code_provenance()["code_sha256"]}


def plot_subgoals(checkpoint: str, out: str, episodes: int = 4, measure: int = 20, snapshots: int = 3,
                  table: str | None = None) -> None:
    """Top-down PointMaze (the paper's Fig. 9) from a trained checkpoint: for `episodes` deterministic
    episodes (reset seeds 0, 1, ...), a row of `snapshots` time steps with the walls, the path so far and
    the decoded waypoints; and, over `measure` episodes, the wall statistics printed and in the title.
    With `table` (a CSV), the statistics are also kept there as the checkpoint's row (replacing an
    earlier one), with the code that trained it and the code that measured it."""
    import mhrl

    state = mhrl.load_checkpoint(checkpoint)
    trainer = mhrl.load_trained(checkpoint, state)  # acts in its probe env, trainer.env: no envs to open
    try:
        if trainer.s.agent != "hier":
            raise SystemExit("subgoals: the checkpoint is of a flat agent, which proposes no subgoals")
        maze = trainer.env.unwrapped.maze
        if maze is None:
            raise SystemExit("subgoals: needs a maze env")
        # One thread, as Trainer.collect_cycle acts: batch-1 products on more threads than are free
        # spin-wait (beside two campaign runs, 12x slower: 197 s against 17 s for one 600-step episode).
        with mhrl.torch_threads(1):
            runs = [subgoal_episode(trainer, seed) for seed in range(max(episodes, measure))]
    finally:
        trainer.close()
    settings = trainer.s
    measured = wall_statistics(maze, runs[:measure])
    print(f"{checkpoint}: " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                                        for k, v in measured.items()))
    if table:
        row = {"checkpoint": os.path.basename(checkpoint).removesuffix(".pt"), "epoch": trainer.epoch,
               "env_steps": state["training"]["env_steps"], "precision": settings.precision,
               **codes(state), **{k: round(float(v), 4) if isinstance(v, float) else v for k, v in measured.items()}}
        kept = []
        if os.path.exists(table):
            with open(table, newline="") as f:
                kept = [r for r in csv.DictReader(f) if r["checkpoint"] != row["checkpoint"]]
        mhrl.write_csv(table, kept + [row])
        print(f"wrote its row in {table}")

    figure, axes = plt.subplots(episodes, snapshots, figsize=(3.3 * snapshots, 3.5 * episodes), squeeze=False)
    colours = ["tab:orange", "tab:blue", "tab:purple", "tab:brown"]
    for row, (episode, episode_axes) in enumerate(zip(runs, axes)):
        path, waypoints = episode["path"], episode["waypoints"]
        times = np.linspace(0, len(waypoints) - 1, snapshots + 2).astype(int)[1:-1]
        for axis, t in zip(episode_axes, times):
            draw_maze(axis, maze)
            axis.plot(path[:t + 1, 0], path[:t + 1, 1], color="tab:green", lw=1.5, label="path")
            axis.scatter(*path[t], s=110, color="tab:green", edgecolor="k", zorder=3, label="agent")
            axis.scatter(*episode["goal"], s=170, marker="*", color="tab:red", edgecolor="k", zorder=3, label="goal")
            for n, point in enumerate(waypoints[t]):
                axis.scatter(*point, s=70, marker="D", zorder=3, color=colours[n % 4], edgecolor="k",
                             label=f"waypoint {n + 1}" + (" (worker's goal)" if n == len(waypoints[t]) - 1 else ""))
            axis.set_title(f"episode {row} (seed {row}), t = {t}: "
                           f"{'reached' if episode['success'] else 'not reached'}", fontsize=8)
    axes[0, 0].legend(fontsize=6.5, loc="lower left")
    figure.suptitle(f"{settings.env}, {settings.hops}-hop planner, epoch {trainer.epoch}. Over "
                    f"{measured['episodes']} episodes: success {measured['success']:.2f}; the goal is behind a wall "
                    f"at {measured['goal_behind_wall']:.0%} of steps, and there\nthe worker's subgoal is reachable in a "
                    f"straight line at {measured['subgoal_reachable_when_goal_behind_wall']:.0%}; "
                    f"{measured['waypoints_in_walls']:.0%} of decoded waypoints lie inside walls "
                    f"({measured['map_in_walls']:.0%} of the map is wall)", fontsize=9)
    figure.tight_layout()
    figure.savefig(out, dpi=110)
    print(f"wrote {out}")


def decoded_subgoals(agent, episodes: list[dict]) -> dict:
    """At every step of the episodes: the state, the goal, the achieved goal and the worker's subgoal
    D(z_w^(N)) (Alg. 3), un-normalised and as the worker gets it (normalised), each (steps, dim)."""
    import torch
    import mhrl

    def steps(key: str) -> np.ndarray:
        values = [e[key] if key == "goal" else e[key][:, :-1] for e in episodes]  # goal: one per action
        return np.concatenate([v.reshape(-1, v.shape[-1]) for v in values])

    state, goal = steps("state"), steps("goal")
    with torch.no_grad():
        _, subgoal = mhrl.refine_waypoints(agent.critic, agent.worker, agent.planner, agent.decoder,
                                           agent.state_norm(state), agent.goal_norm(goal), agent.s.hops,
                                           agent.quadrant(state))
    return {"state": state, "goal": goal, "achieved": steps("achieved_goal"), "subgoal_normalised": subgoal.numpy(),
            "subgoal": agent.goal_norm.denormalise(subgoal).numpy()}


def push_frame(goal: np.ndarray, achieved: np.ndarray, **points: np.ndarray) -> dict:
    """Points (steps, 3) in a frame that follows the push, at the steps where the object is still more
    than 0.05 m (the success threshold) from the goal: origin at the object, x' along the table from
    the object towards the goal, y' across (to the left), z' height above the goal (FetchPush's goals
    lie on the table: the centre of the resting 5 cm cube, 0.025 m above the table top).
    Returns the goal and each of the points in that frame, in metres."""
    away = np.linalg.norm(goal - achieved, axis=-1) > 0.05
    goal, achieved = goal[away], achieved[away]
    along = goal[:, :2] - achieved[:, :2]
    along /= np.maximum(np.linalg.norm(along, axis=-1, keepdims=True), 1e-9)
    across = np.stack([-along[:, 1], along[:, 0]], -1)

    def frame(point: np.ndarray) -> np.ndarray:
        offset = point[:, :2] - achieved[:, :2]
        return np.stack([(offset * along).sum(-1), (offset * across).sum(-1), point[:, 2] - goal[:, 2]], -1)

    return {"goal": frame(goal), **{name: frame(point[away]) for name, point in points.items()}}


def plot_fetch_subgoals(checkpoints: list[str], out: str, n_episodes: int = 50) -> None:
    """Where a hierarchical FetchPush agent's subgoals lie relative to the object and the goal: for
    each checkpoint, its evaluation episodes (the seeds of mhrl.py --eval) in the frame of push_frame,
    seen from above and from the side. The medians are in the titles, printed as a table, and kept
    with the provenance of both codes (the one that trained, the one that measured) in a CSV beside
    the figure (OUT.png -> OUT.csv), so that the table can be rechecked without the checkpoints."""
    import mhrl

    figure, axes = plt.subplots(len(checkpoints), 2, figsize=(10, 3.6 * len(checkpoints)), squeeze=False)
    rows = []
    for (top, side), path in zip(axes, checkpoints):
        state = mhrl.load_checkpoint(path)
        trainer = mhrl.load_trained(path, state, eval_episodes=n_episodes, threads=1)
        try:
            if trainer.s.agent != "hier" or not trainer.s.env.startswith("FetchPush"):
                raise SystemExit(f"fetch-subgoals: {path} is not a hierarchical FetchPush checkpoint")
            trainer.open_envs()
            episodes: list[dict] = []
            with mhrl.torch_threads(1):  # as plot_subgoals acts
                success = mhrl.evaluate(trainer.agent, trainer.eval_envs, trainer.info, n_episodes,
                                        np.random.default_rng([trainer.s.seed, 2]), episodes)
                steps = decoded_subgoals(trainer.agent, episodes)
            points = push_frame(steps["goal"], steps["achieved"], subgoal=steps["subgoal"], gripper=steps["state"][:, :3])
        finally:
            trainer.close()
        goal, subgoal, gripper = points["goal"], points["subgoal"], points["gripper"]
        below = float(np.mean(subgoal[:, 2] < -0.025))  # the object's centre sits 0.025 m above the table
        name = os.path.basename(path)[:-3]
        medians = (np.median(goal[:, 0]), np.median(subgoal[:, 0]), np.median(np.abs(subgoal[:, 1])),
                   np.median(subgoal[:, 2]))
        rows.append({"checkpoint": name, "epoch": trainer.epoch, "precision": trainer.s.precision,
                     **codes(state), "episodes": n_episodes,
                     "success": round(success, 4), "steps": len(goal),
                     **{column: round(float(m), 4) for column, m in zip(FETCH_SUBGOAL_MEDIANS, medians)},
                     "below_table_top": round(below, 4)})
        show = np.random.default_rng(0).permutation(len(goal))[:1500]
        for axis, (i, j), ylabel in [(top, (0, 1), "across (m)"), (side, (0, 2), "height above the goal (m)")]:
            axis.scatter(gripper[show, i], gripper[show, j], s=3, color="0.6", label="gripper")
            axis.scatter(subgoal[show, i], subgoal[show, j], s=3, color="tab:green", label="worker's subgoal")
            axis.scatter(goal[show, i], goal[show, j], s=8, marker="x", color="tab:red", label="goal")
            axis.scatter([0], [0], s=60, marker="s", color="k", label="object")
            axis.axhline(0, color="0.3", lw=0.8, ls=":")
            axis.set_xlabel("ahead: from the object towards the goal (m)")
            axis.set_ylabel(ylabel)
            axis.grid(alpha=0.3)
        side.axhline(-0.025, color="k", lw=1.2, label="table top")
        top.set_aspect("equal", adjustable="datalim")
        top.set_title(f"{name}, epoch {trainer.epoch}: success {success:.2f} over {n_episodes} "
                      f"episodes\nfrom above; median subgoal {medians[1]:.2f} m ahead (goal {medians[0]:.2f}), "
                      f"{medians[2]:.2f} m across", fontsize=8.5)
        side.set_title(f"from the side; median subgoal height {medians[3]:+.2f} m, "
                       f"{below:.0%} below the table top", fontsize=8.5)
    axes[0, 0].legend(fontsize=7, loc="upper left")
    axes[0, 1].legend(*[x[-1:] for x in axes[0, 1].get_legend_handles_labels()], fontsize=7, loc="lower right")
    figure.suptitle("FetchPush: the worker's subgoals D(z_w^(N)) at every evaluation step with the object not yet "
                    "at the goal,\nin a frame that moves with the push (object at 0, the goal straight ahead)",
                    fontsize=9.5)
    figure.tight_layout(rect=(0, 0, 1, 1 - 0.7 / figure.get_figheight()))  # room for the two-line title
    figure.savefig(out, dpi=110)
    plt.close(figure)
    table = os.path.splitext(out)[0] + ".csv"
    mhrl.write_csv(table, rows)
    print("\n".join(fetch_subgoal_table(rows)))
    print(f"wrote {out} and {table}")


FETCH_SUBGOAL_MEDIANS = ("goal_ahead_m", "subgoal_ahead_m", "subgoal_across_abs_m", "subgoal_height_m")


def fetch_subgoal_table(rows: list[dict]) -> list[str]:
    """A markdown table of the rows of plot_fetch_subgoals' CSV (printed with the figure)."""
    lines = ["| checkpoint | trained by | success | steps | goal ahead (m) | subgoal ahead (m) | "
             "subgoal across, abs (m) | subgoal height (m) | subgoals below the table top |",
             "|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        medians = " | ".join(f"{float(row[column]):.3f}" for column in FETCH_SUBGOAL_MEDIANS)
        lines.append(f"| {row['checkpoint']} | {row['run_code'] or 'unrecorded'} | {float(row['success']):.2f} | "
                     f"{row['steps']} | {medians} | {float(row['below_table_top']):.2f} |")
    return lines


if __name__ == "__main__":
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `| head` ends it quietly, as it ends Unix tools
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    subgoals = commands.add_parser("subgoals", help="the decoded waypoints of a hierarchical PointMaze checkpoint")
    subgoals.add_argument("checkpoint")
    subgoals.add_argument("out")
    subgoals.add_argument("--episodes", type=int, default=4, help="episodes drawn, a row each [4]")
    subgoals.add_argument("--measure", type=int, default=20, help="episodes the wall statistics count [20]")
    subgoals.add_argument("--table", default=None, help="CSV to keep the statistics in, a row per checkpoint")
    fetch = commands.add_parser("fetch-subgoals", help="where the worker's subgoals lie, hierarchical FetchPush checkpoints")
    fetch.add_argument("out")
    fetch.add_argument("checkpoints", nargs="+")
    fetch.add_argument("--episodes", type=int, default=50, help="evaluation episodes per checkpoint [50]")
    args = parser.parse_args()
    if args.command == "subgoals":
        plot_subgoals(args.checkpoint, args.out, args.episodes, args.measure, table=args.table)
    else:
        plot_fetch_subgoals(args.checkpoints, args.out, args.episodes)
