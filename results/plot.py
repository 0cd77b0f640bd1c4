"""Figures and tables for results/ from the CSV logs of mhrl.py runs.

    python results/plot.py curves results/exp1_pointmaze      # -> results/exp1_pointmaze.png + a table
    python results/plot.py subgoals CHECKPOINT.pt results/pointmaze_subgoals.png

An experiment folder holds one sub-folder per method, each with one CSV per seed (seed0.csv, ...).
Curves are success rate against env steps, mean +- standard error over seeds. The table's final
success of a run is its mean over the last 3 epochs that every seed of the method reached (one
evaluation is only --eval-episodes episodes); the table gives mean +- standard error over seeds.
"""
from __future__ import annotations

import csv
import glob
import os
import sys

import matplotlib

matplotlib.use("Agg")  # files only, no screen
import matplotlib.pyplot as plt
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def read_log(path: str) -> dict[str, np.ndarray]:
    rows = list(csv.DictReader(open(path)))
    return {key: np.array([float(r[key]) for r in rows]) for key in rows[0]} if rows else {}


def mean_and_standard_error(curves: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, int]:
    """Over the epochs every seed has reached."""
    length = min(len(c) for c in curves)
    stacked = np.stack([c[:length] for c in curves])
    error = stacked.std(0, ddof=1) / np.sqrt(len(curves)) if len(curves) > 1 else np.zeros(length)
    return stacked.mean(0), error, length


def plot_curves(folder: str) -> str:
    methods = sorted(d for d in os.listdir(folder) if glob.glob(os.path.join(folder, d, "*.csv")))
    figure, axis = plt.subplots(figsize=(6, 4))
    table = ["| method | seeds | env steps | updates | wall minutes per run | final success, last 3 epochs (mean ± s.e.) |",
             "|---|---|---|---|---|---|"]
    for method in methods:
        logs = [read_log(p) for p in sorted(glob.glob(os.path.join(folder, method, "*.csv")))]
        logs = [log for log in logs if log]
        if not logs:
            continue
        mean, error, length = mean_and_standard_error([log["success_rate"] for log in logs])
        steps = logs[0]["env_steps"][:length]
        axis.plot(steps, mean, label=f"{method} ({len(logs)} seeds)")
        axis.fill_between(steps, mean - error, mean + error, alpha=0.25)
        minutes = np.mean([log["wall_seconds"][length - 1] for log in logs]) / 60
        final = [log["success_rate"][max(0, length - 3):length].mean() for log in logs]
        final_error = np.std(final, ddof=1) / np.sqrt(len(final)) if len(final) > 1 else 0.0
        table.append(f"| {method} | {len(logs)} | {int(steps[-1]):,} | {int(logs[0]['updates'][length - 1]):,} | "
                     f"{minutes:.1f} | {np.mean(final):.3f} ± {final_error:.3f} |")
    axis.set_xlabel("env steps")
    axis.set_ylabel("success rate")
    axis.set_ylim(-0.02, 1.02)
    axis.set_title(os.path.basename(os.path.normpath(folder)))
    axis.legend(fontsize=8)
    figure.tight_layout()
    out = os.path.normpath(folder) + ".png"
    figure.savefig(out, dpi=120)
    print("\n".join(table))
    print(f"wrote {out}")
    return out


def plot_subgoals(checkpoint: str, out: str, snapshots: int = 3, seed: int = 0) -> None:
    """Top-down PointMaze: walls, the agent's path, and the decoded waypoints z_w^(1..N) at a few
    time steps of one deterministic episode (the paper's Fig. 9), from a trained checkpoint."""
    sys.path.insert(0, ROOT)
    import torch
    import mhrl

    state = mhrl.load_checkpoint(checkpoint)
    settings = mhrl.settings_from_checkpoint(state)
    if settings.agent != "hier":
        raise SystemExit("subgoals: the checkpoint is of a flat agent, which proposes no subgoals")
    trainer = mhrl.Trainer(settings)
    trainer.agent.load_state_dict(state["agent"])
    agent, env = trainer.agent, trainer.env
    maze = env.unwrapped.maze
    if maze is None:
        raise SystemExit("subgoals: needs a maze env")

    obs, _ = env.reset(seed=seed)
    path, waypoints_over_time = [obs["achieved_goal"].copy()], []
    with torch.no_grad():
        for _ in range(trainer.info.horizon):
            raw_state, raw_goal = obs["observation"][None], obs["desired_goal"][None]
            s, g = agent.state_norm(raw_state), agent.goal_norm(raw_goal)
            waypoints, _ = mhrl.refine_waypoints(agent.critic, agent.worker, agent.planner, agent.decoder,
                                                 s, g, agent.quadrant(raw_state), settings.hops)
            decoded = [agent.decoder(z).clamp(-settings.clip_normalised, settings.clip_normalised)
                       * agent.goal_norm.std + agent.goal_norm.mean for z in waypoints[1:]]
            waypoints_over_time.append(np.concatenate([d.numpy() for d in decoded]))
            obs, _, _, _, info = env.step(agent.act(raw_state, raw_goal)[0] * trainer.info.max_action)
            path.append(obs["achieved_goal"].copy())
    path = np.array(path)
    times = np.linspace(0, len(waypoints_over_time) - 1, snapshots + 2).astype(int)[1:-1]
    figure, axes = plt.subplots(1, snapshots, figsize=(4 * snapshots, 4.2))
    scale = maze.maze_size_scaling
    for axis, t in zip(np.atleast_1d(axes), times):
        for i, row in enumerate(maze.maze_map):
            for j, cell in enumerate(row):
                if cell == 1:
                    x, y = (j + 0.5) * scale - maze.x_map_center, maze.y_map_center - (i + 0.5) * scale
                    axis.add_patch(plt.Rectangle((x - scale / 2, y - scale / 2), scale, scale, color="0.35"))
        axis.plot(path[:t + 1, 0], path[:t + 1, 1], color="tab:green", lw=1.5, label="path")
        axis.scatter(*path[t], s=120, color="tab:green", edgecolor="k", zorder=3, label="agent")
        axis.scatter(*obs["desired_goal"], s=180, marker="*", color="tab:red", edgecolor="k", zorder=3, label="goal")
        for n, point in enumerate(waypoints_over_time[t]):
            axis.scatter(*point, s=80, marker="D", zorder=3, label=f"waypoint {n + 1}",
                         color=["tab:orange", "tab:blue", "tab:purple", "tab:brown"][n % 4], edgecolor="k")
        axis.set_title(f"t = {t}")
        axis.set_aspect("equal")
        axis.set_xlim(-maze.x_map_center, maze.x_map_center)
        axis.set_ylim(-maze.y_map_center, maze.y_map_center)
        axis.set_xticks([])
        axis.set_yticks([])
    np.atleast_1d(axes)[0].legend(fontsize=7, loc="lower left")
    success = bool(info[trainer.info.success_key])
    figure.suptitle(f"{settings.env}, {settings.hops}-hop planner, epoch {state['training']['epoch']}: "
                    f"episode {'reached' if success else 'did not reach'} the goal")
    figure.tight_layout()
    figure.savefig(out, dpi=120)
    print(f"wrote {out}")


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "curves":
        for folder in sys.argv[2:]:
            plot_curves(folder)
    elif len(sys.argv) == 4 and sys.argv[1] == "subgoals":
        plot_subgoals(sys.argv[2], sys.argv[3])
    else:
        raise SystemExit(__doc__)
