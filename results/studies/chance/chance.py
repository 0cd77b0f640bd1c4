"""Chance levels for results/stats.py (its CHANCE): the success rate of the zero action, by the env's
success flag at the last step of each episode (as mhrl.py evaluates), over EPISODES episodes with
reset seeds 0, 1, ...

    python results/studies/chance/chance.py FetchPush-v4 FetchPickAndPlace-v4 FetchSlide-v4 HandManipulateEggRotate-v1
    python results/studies/chance/chance.py FetchPickAndPlace-v4 --run-seed 2 --epochs 5

--run-seed S: instead, the zero action on the evaluation episodes of a run of --seed S, epoch by
epoch (mhrl.evaluate with the seeds of Trainer.evaluate_epoch), 100 episodes each: what every
method of that seed scores by chance at each epoch, since they all play those episodes.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(HERE))))  # the repository, for mhrl.py
import mhrl  # noqa: E402

EPISODES = 200


def zero_action_success(env_id: str, episodes: int = EPISODES) -> float:
    env, info = mhrl.probe_env(env_id)
    try:
        successes = []
        for seed in range(episodes):
            env.reset(seed=seed)
            step_info = {}
            for _ in range(info.horizon):
                _, _, _, _, step_info = env.step(np.zeros(info.action_dim, np.float32))
            successes.append(float(step_info[info.success_key]))
        return float(np.mean(successes))
    finally:
        env.close()


class ZeroAction:
    """An agent for mhrl.evaluate that always acts 0."""
    hierarchical = False

    def __init__(self, action_dim: int):
        self.action_dim, self.s = action_dim, argparse.Namespace(replan_every=1, plan_delay=0)

    def act(self, raw_state, raw_goal, rng=None, subgoal=None) -> np.ndarray:
        return np.zeros((raw_state.shape[0], self.action_dim), np.float32)


def zero_action_by_epoch(env_id: str, run_seed: int, epochs: int, episodes: int = 100) -> list[float]:
    """The zero action's success on the evaluation episodes of epochs 1..epochs of a run of --seed run_seed."""
    gym, (env, info) = mhrl.import_gymnasium(), mhrl.probe_env(env_id)
    env.close()
    envs = gym.vector.SyncVectorEnv([lambda: gym.make(env_id)] * min(episodes, 100),
                                    autoreset_mode=gym.vector.AutoresetMode.DISABLED)
    try:
        return [mhrl.evaluate(ZeroAction(info.action_dim), envs, info, episodes,
                              np.random.default_rng([run_seed, epoch, 1])) for epoch in range(epochs)]
    finally:
        envs.close()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("envs", nargs="*", default=["FetchPush-v4"])
    parser.add_argument("--run-seed", type=int)
    parser.add_argument("--epochs", type=int, default=5)
    args = parser.parse_args()
    for env_id in args.envs:
        if args.run_seed is None:
            print(f"{env_id}: zero-action success {zero_action_success(env_id):.3f} over {EPISODES} episodes", flush=True)
        else:
            by_epoch = zero_action_by_epoch(env_id, args.run_seed, args.epochs)
            print(f"{env_id}, the evaluation episodes of --seed {args.run_seed}, epochs 1-{args.epochs}: zero-action "
                  f"success {', '.join(f'{x:.2f}' for x in by_epoch)}", flush=True)
