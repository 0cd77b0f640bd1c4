"""Should the decoded subgoal be clamped before the worker gets it? The measurement behind tutorial
Sec. 8, item 2 (2026-12-15, on the hierarchical checkpoints of runs that have since left results/).

    python results/studies/subgoal_clamp/subgoal_clamp.py CHECKPOINT [CHECKPOINT ...]

mhrl up to commit c18f24c clamped the decoded subgoal D(z_w^(N)) to the normaliser's +-5 before
handing it to the worker (the worker only trains on normalised goals in [-5, 5]); the paper's
Algorithm 3 and the authors do not, and the planner's objective (Eq. 8) is computed with the
unclamped subgoal. Each checkpoint is evaluated twice on the same episodes (the seeds of
`python mhrl.py --eval CHECKPOINT`): as mhrl acts now (unclamped) and with the old clamp. Printed per
checkpoint: both success rates, the paired difference with a 95% bootstrap interval over episodes,
the share of evaluation states whose decoded subgoal has a coordinate beyond +-5 and the largest
|coordinate|, and `bound_gap` of planner_diagnostics (Eq. 9: >= 0 for an MRN critic).
The agent acts as trained: the checkpoints measured on 2026-12-15 were trained (and collected) with the clamp.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys

import numpy as np
import torch

STUDIES = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [os.path.dirname(os.path.dirname(STUDIES)), os.path.join(STUDIES, "subgoals")]
import mhrl  # noqa: E402
from plot import decoded_subgoals  # noqa: E402  (results/studies/subgoals/plot.py)


@contextlib.contextmanager
def clamped_subgoals(clip: float):
    """Agent.act as it was: only the final decoded subgoal clamped to +-clip (the waypoints' decoded
    goals inside refine_waypoints, which re-estimate the contexts, never were)."""
    refine = mhrl.refine_waypoints

    def refine_then_clamp(*args, **kwargs):
        waypoints, subgoal = refine(*args, **kwargs)
        return waypoints, subgoal.clamp(-clip, clip)

    mhrl.refine_waypoints = refine_then_clamp
    try:
        yield
    finally:
        mhrl.refine_waypoints = refine


def episode_successes(trainer: mhrl.Trainer, n: int, episodes_out: list) -> np.ndarray:
    """mhrl.evaluate's loop, keeping each episode's success (0 or 1) for the paired difference."""
    rng, successes = np.random.default_rng([trainer.s.seed, 2]), []  # the seeds of mhrl.py --eval
    while len(successes) < n:
        episodes, success = mhrl.run_episodes(trainer.agent, trainer.eval_envs, trainer.info, rng, explore=False)
        successes += list(success)
        episodes_out.append(episodes)
    return np.asarray(successes[:n], dtype=np.float64)


def subgoal_range(agent: mhrl.Agent, episodes: list[dict], clip: float) -> tuple[float, float]:
    """Share of the episodes' states whose decoded subgoal has a coordinate beyond +-clip, and the
    largest |coordinate| (normalised units)."""
    subgoal = np.abs(decoded_subgoals(agent, episodes)["subgoal_normalised"])
    return float((subgoal > clip).any(-1).mean()), float(subgoal.max())


def measure(path: str, n: int) -> str:
    trainer = mhrl.load_trained(path, eval_episodes=n, threads=1)
    settings = trainer.s
    try:
        trainer.open_envs()
        episodes: list[dict] = []
        unclamped = episode_successes(trainer, n, episodes)
        with clamped_subgoals(settings.clip_normalised):
            clamped = episode_successes(trainer, n, [])
        beyond, largest = subgoal_range(trainer.agent, episodes, settings.clip_normalised)
        gap = mhrl.planner_diagnostics(trainer.agent, episodes)["bound_gap"]
    finally:
        trainer.close()
    rng = np.random.default_rng(0)
    pick = rng.integers(0, n, (10_000, n))
    low, high = np.percentile((unclamped - clamped)[pick].mean(1), [2.5, 97.5])
    name = os.path.basename(path)[:-3]
    return (f"| {name} | {trainer.epoch} | {settings.precision} | {unclamped.mean():.3f} | "
            f"{clamped.mean():.3f} | {unclamped.mean() - clamped.mean():+.3f} [{low:+.3f}, {high:+.3f}] | "
            f"{beyond:.3f} | {largest:.2f} | {gap:.4f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", help="checkpoints of hierarchical runs")
    parser.add_argument("--episodes", type=int, default=200, help="evaluation episodes per variant [200]")
    args = parser.parse_args()
    paths = args.checkpoints
    torch.set_num_threads(1)
    print(f"{args.episodes} episodes per variant, the same episodes for both (seeds of mhrl.py --eval)\n")
    print("| checkpoint | epochs | precision | success, unclamped (mhrl now) | success, clamped (up to c18f24c) | "
          "difference [95% CI] | states with a coordinate beyond ±5 | largest coordinate | bound_gap |")
    print("|---|---|---|---|---|---|---|---|---|")
    for path in paths:
        print(measure(path, args.episodes), flush=True)


if __name__ == "__main__":
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `| head` ends it quietly, as it ends Unix tools
    main()
