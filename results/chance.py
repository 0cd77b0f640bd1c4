"""Chance levels for results/stats.py (its CHANCE): the success rate of the zero action, by the env's
success flag at the last step of each episode (as mhrl.py evaluates), over EPISODES episodes with
reset seeds 0, 1, ...

    python results/chance.py FetchPush-v4 FetchPickAndPlace-v4 FetchSlide-v4 HandManipulateEggRotate-v1
"""
from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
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


if __name__ == "__main__":
    for env_id in sys.argv[1:] or ["FetchPush-v4"]:
        print(f"{env_id}: zero-action success {zero_action_success(env_id):.3f} over {EPISODES} episodes", flush=True)
