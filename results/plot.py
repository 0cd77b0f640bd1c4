"""Figures for results/ from the CSV logs of mhrl.py runs.

    python results/plot.py curves results/exp1_pointmaze_small ...   # -> results/exp1_pointmaze_small.png, ...
    python results/plot.py subgoals CHECKPOINT.pt results/pointmaze_subgoals.png

An experiment folder holds one sub-folder per method, each with one CSV per seed (seed0.csv, ...).
Curves: success rate against env steps (left) and against wall-clock minutes (right), the line the
interquartile mean over seeds at each evaluation, the band its 95% stratified-bootstrap interval
over seeds (rliable, via results/stats.py, which also prints the tables), the dashed line the
zero-action chance level.
"""
from __future__ import annotations

import os
import sys

import matplotlib

matplotlib.use("Agg")  # files only, no screen
import matplotlib.pyplot as plt
import numpy as np

import stats  # results/stats.py, beside this file

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Colour by agent and worker, dashes for the concat critic: a method looks the same in every figure.
STYLES = {"flat": ("tab:blue", "-"), "flat_capable": ("tab:blue", "-"), "flat_mrn": ("tab:blue", "-"),
          "flat_concat": ("tab:blue", "--"), "hier_reg0": ("tab:orange", "-"), "hier_reg1": ("tab:green", "-"),
          "hier_quadrants_reg0": ("tab:orange", "-"), "hier_quadrants_reg1": ("tab:green", "-"),
          "hier_mrn_reg1": ("tab:green", "-"), "hier_concat_reg1": ("tab:green", "--"),
          "hops1": ("tab:purple", "-"), "hops2": ("tab:green", "-"), "hops4": ("tab:red", "-")}


def plot_curves(folder: str) -> str:
    name = os.path.basename(os.path.normpath(folder))
    chance = stats.CHANCE[stats.env_of(folder)]
    figure, (by_steps, by_minutes) = plt.subplots(1, 2, figsize=(11, 4.4), sharey=True)
    top, seeds = chance, set()
    for i, (method, runs) in enumerate(stats.method_logs(folder).items()):
        length = stats.common_length(runs)
        curves = np.stack([run["success_rate"][:length] for run in runs])  # (seeds, epochs)
        iqm, low, high = stats.iqm_curve(curves)
        steps = runs[0]["env_steps"][:length]
        minutes = np.mean([run["wall_seconds"][:length] for run in runs], axis=0) / 60  # mean over seeds
        colour, dashes = STYLES.get(method, (None, "-"))
        for axis, x in [(by_steps, steps), (by_minutes, minutes)]:
            # Each method drawn thinner than the one before, so that identical curves stay visible.
            line, = axis.plot(x, iqm, color=colour, ls=dashes, lw=3.0 - 0.5 * i, marker="o", ms=2.5,
                              label=f"{stats.label(method)} ({len(runs)} seeds)")
            axis.fill_between(x, low, high, color=line.get_color(), alpha=0.15, lw=0)
        top, seeds = max(top, high.max()), seeds | {len(runs)}
    for axis in (by_steps, by_minutes):
        axis.axhline(chance, color="0.3", ls=":", lw=1.2, label=f"chance, zero action ({chance:g})")
        axis.grid(alpha=0.3)
    by_steps.set_xlabel("env steps")
    by_steps.xaxis.set_major_formatter(lambda x, _: f"{x / 1000:g}k")
    by_minutes.set_xlabel("wall-clock minutes (mean over seeds; two runs at a time on 2 cores)")
    by_steps.set_ylabel("success rate")
    margin = 0.04 * max(top, 0.05)
    by_steps.set_ylim(-margin, top + 2 * margin)  # fitted to the bands and the chance line
    handles, labels = by_steps.get_legend_handles_labels()
    figure.legend(handles, labels, loc="lower center", ncol=3, fontsize=8.5, frameon=False)
    figure.suptitle(f"{stats.TITLES.get(name, name)}\n"
                    f"line: IQM over {' or '.join(map(str, sorted(seeds)))} seeds of the success rate, each point an "
                    f"evaluation of {stats.flag(folder, '--eval-episodes')} episodes; "
                    f"band: its 95% CI, stratified bootstrap over seeds", fontsize=9.5)
    figure.tight_layout(rect=(0, 0.06 * ((len(labels) + 2) // 3), 1, 1))
    out = os.path.normpath(folder) + ".png"
    figure.savefig(out, dpi=120)
    plt.close(figure)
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
