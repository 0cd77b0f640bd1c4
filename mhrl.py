#!/usr/bin/env python
"""mhrl: "Decoupling Planning from Control: Stable Hierarchical RL with a Learned Metric Space"
(Mitsuhashi & Ishii) in one file.

A goal-conditioned DDPG + HER agent whose critic is a Metric Residual Network (MRN, Sec. 3.4), so
that -Q is a quasipseudometric on a learned latent space. A planner proposes latent subgoals on
the geodesics of that space (Eq. 1, Eq. 8), a decoder turns them into goals (Eq. 4), and a worker,
trained on hindsight-relabelled goals only (Eq. 3), reaches them. A trajectory regulariser pushes
the critic towards triangle equality along experienced paths (Eq. 2).

    python mhrl.py --env FetchPush-v4 --worker small
    python mhrl.py --help

The file has two parts. The method comes first, in the paper's order: settings, the environment's
facts, the networks (MRN critic, worker, planner, decoder), the replay buffer with its normalisers,
HER and triplets, the losses (Eqs. 2, 3, 4), the planner's objective (Eqs. 5-9), the agent with
acting (Algorithms 2-3) and its update, and training (Algorithm 1). Below a labelled line comes
what runs it: vector envs, precision, progress, checkpoints and logs, run files, presets, the
command line and agent files. A trained agent's video and its worker's ONNX export are scripts in
results/agents/. tutorial.md derives every equation beside the lines below that implement it; it
also lists the authors' settings that the defaults come from.
"""
from __future__ import annotations

import contextlib
import copy
import csv
import dataclasses
import functools
import hashlib
import math
import multiprocessing
import multiprocessing.connection
import os
import signal
import subprocess
import sys
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


# ==================================================================================================
# Settings: the authors' defaults (tutorial.md, "The authors' settings"). The command line is built
# from this dataclass, one flag per field, its help the field's description.
# ==================================================================================================
def setting(default, help: str, choices=None):
    return field(default=default, metadata={"help": help, "choices": choices})


@dataclass
class Settings:
    # What to run
    env: str = setting("FetchPush-v4", "Gymnasium-Robotics goal-conditioned env id")
    agent: str = setting("hier", "hier: planner + worker (the paper's method); flat: MRN DDPG+HER baseline",
                         ["hier", "flat"])
    worker: str = setting("small", "small: 1 hidden layer of 8; capable: 3 of 256; quadrants: 4 small ones (Sec. 5.4)",
                          ["small", "capable", "quadrants"])
    critic: str = setting("mrn", "mrn: Metric Residual Network (Sec. 3.4); concat: the Eq. (10) ablation",
                          ["mrn", "concat"])
    hops: int = setting(2, "planner refinement hops N of Eq. (8) and Algorithm 3")
    reg: Optional[float] = setting(None, "lambda of Eq. (2), the trajectory regulariser weight (default 1 for hier, 0 for flat)")
    seed: int = setting(0, "seed of every random number the run draws")
    # Schedule
    preset: str = setting("paper", "paper: the authors' schedule, the defaults of the flags below; laptop: a shorter "
                          "schedule for two CPU cores (PointMaze only); flags given override it", ["paper", "laptop"])
    epochs: int = setting(100, "training epochs (an evaluation and a checkpoint after each)")
    cycles: int = setting(50, "cycles per epoch: collect, then update")
    episodes: int = setting(20, "episodes collected per cycle, side by side in a vector env")
    updates: int = setting(40, "gradient updates per cycle")
    batch_size: int = setting(1024, "transitions per minibatch, and regulariser triplets per minibatch")
    eval_episodes: int = setting(100, "deterministic evaluation episodes after each epoch")
    flat_acting_every: int = setting(5, "hier: at every epoch that is a multiple of this, evaluate again on the "
                                     "same episodes acting flat, a = pi_ll(s, g) (the log's "
                                     "success_rate_flat_acting; 0: never)")
    replan_every: int = setting(1, "hier: the planner and decoder give the worker a new subgoal every K steps and "
                                "it acts on the last one in between, in collection and evaluation (1: at every "
                                "step, Algorithm 3)")
    plan_delay: int = setting(0, "hier, evaluation only: the subgoal the worker acts on was planned from the state "
                              "this many steps earlier, as after a network round trip (0: none)")
    # Optimisation
    lr: float = setting(1e-3, "Adam learning rate of critic, worker, planner and decoder")
    gamma: float = setting(0.98, "discount")
    rho: float = setting(0.9, "Polyak coefficient of the target nets, applied once per cycle")
    buffer_size: int = setting(1_000_000, "replay capacity in transitions (stored as whole episodes)")
    relabel_prob: float = setting(0.8, "HER 'future' relabelling probability")
    action_noise: float = setting(0.2, "Gaussian exploration noise, in units of max action")
    random_action_prob: float = setting(0.3, "probability of a uniform random action while collecting")
    action_penalty: float = setting(1.0, "weight of mean((a / max_action)^2) in the worker loss")
    clip_obs: float = setting(200.0, "clip raw states and goals to +-this before normalising")
    clip_normalised: float = setting(5.0, "clip normalised inputs to +-this")
    std_floor: float = setting(0.01, "smallest standard deviation the normalisers divide by")
    # Networks
    hidden: int = setting(256, "width of every critic, planner and decoder layer; also the latent size d")
    metric_dim: int = setting(16, "output size of the symmetric head phi")
    asym_heads: int = setting(16, "number K of asymmetric heads h_i")
    small_hidden: int = setting(8, "hidden units of the small worker")
    capable_hidden: int = setting(256, "hidden units per layer of the capable worker")
    capable_layers: int = setting(3, "hidden layers of the capable worker")
    # Machine and files
    threads: int = setting(0, "torch threads (0: every core this process may use; use 1 per run when running two)")
    minutes: float = setting(0.0, "stop at the first epoch end after this many minutes of training in this "
                             "invocation (the log's wall_seconds), checkpoint and log written (0: no limit; "
                             "--resume trains on)")
    precision: str = setting("auto", "bf16: hidden layers' matrix products in bf16, heads, losses, optimiser in fp32; "
                             "auto: bf16 where the CPU has bf16 products that pay for the batch (AMX-BF16; "
                             "AVX512-BF16 from batch 256), else fp32", ["auto", "fp32", "bf16"])
    vector: str = setting("sync", "sync: every env in this process; async: Gymnasium's AsyncVectorEnv, a process "
                          "per env", ["sync", "async"])
    log: str = setting("", "CSV file that gets one row per epoch (a fresh run refuses one that holds rows; "
                       "a resume continues its run's own log)")
    save: str = setting("", "checkpoint rewritten atomically after every epoch (a fresh run refuses an existing "
                        "one; a resume saves to the checkpoint it resumes)")
    save_agent: str = setting("", "agent file rewritten after every epoch: the trained agent without replay buffer "
                              "or optimisers (~2 MB), for --eval and results/agents/")
    overwrite: bool = setting(False, "let this run replace a --log or --save that holds another run's rows or "
                              "checkpoint (never one that a running run holds)")
    eval: str = setting("", "evaluate this checkpoint or agent file, print its success rate and exit")
    resume: str = setting("", "continue the run saved in this checkpoint")
    export_agent: tuple = setting((), "CKPT OUT: write the agent file OUT of checkpoint CKPT (as --save-agent)")

    @property
    def lam(self) -> float:
        if self.reg is not None:
            return self.reg
        return 1.0 if self.agent == "hier" else 0.0


class UsageError(Exception):
    """Wrong input from the user: printed as one line, no traceback."""


class TrainingDiverged(Exception):
    """A loss became NaN or infinite."""


class RunFailed(Exception):
    """The run cannot go on (a file cannot be written, an env process died): one line, exit code 1."""


# ==================================================================================================
# Environment: Gymnasium-Robotics goal-conditioned tasks, sparse {-1, 0} reward, fixed horizon.
# ==================================================================================================
MUJOCO_BREAKS_FETCH_FROM = (3, 12)  # gymnasium-robotics 1.4.2 Fetch/Hand construction fails from here


def import_gymnasium():
    import gymnasium as gym
    with warnings.catch_warnings(), contextlib.redirect_stderr(open(os.devnull, "w")):
        warnings.simplefilter("ignore")
        import gymnasium_robotics
    gym.register_envs(gymnasium_robotics)
    return gym


@dataclass
class EnvInfo:
    """What the agent needs to know about a task."""
    env_id: str
    state_dim: int
    goal_dim: int
    action_dim: int
    max_action: float
    horizon: int
    reward_shift: float  # added to compute_reward so that success is 0 and failure -1
    success_key: str  # the info entry that flags success
    has_quadrants: bool  # the state starts with an (x, y) position centred on the origin (mazes)
    step_seconds: float = 0.0  # measured cost of one env.step, to choose the vector env


def probe_env(env_id: str):
    """Build one env, check it is goal-conditioned, and return (env, EnvInfo)."""
    gym = import_gymnasium()
    if env_id not in gym.registry:
        raise UsageError(f"unknown env '{env_id}'; try FetchPush-v4, FetchPickAndPlace-v4, FetchSlide-v4, "
                         "HandManipulateEggRotate-v1 or PointMaze_Medium_Diverse_GR-v3")
    entry = str(gym.registry[env_id].entry_point)
    if "fetch" in entry.lower() or "hand" in entry.lower():
        import mujoco
        version = tuple(int(p) for p in mujoco.__version__.split(".")[:2])
        if version >= MUJOCO_BREAKS_FETCH_FROM:
            raise UsageError(f"mujoco {mujoco.__version__} breaks gymnasium-robotics 1.4.2's Fetch and Hand envs; "
                             "run: pip install 'mujoco<3.12' (requirements.txt pins a working one)")
    try:
        env = gym.make(env_id)
    except Exception as error:  # noqa: BLE001 - an env that cannot be built is the user's input
        raise UsageError(f"cannot build env '{env_id}': {type(error).__name__}: {error}".splitlines()[0])
    space = env.observation_space
    keys = {"observation", "achieved_goal", "desired_goal"}
    if not (hasattr(space, "spaces") and keys <= set(space.spaces)) or not hasattr(env.unwrapped, "compute_reward"):
        raise UsageError(f"env '{env_id}' is not goal-conditioned (needs observation/achieved_goal/desired_goal "
                         "and compute_reward); use a Gymnasium-Robotics goal env")
    if env.spec.max_episode_steps is None:
        raise UsageError(f"env '{env_id}' has no episode limit; mhrl needs a fixed horizon")
    obs, info = env.reset(seed=0)
    tick = time.perf_counter()
    for _ in range(20):
        _, _, _, _, info = env.step(env.action_space.sample())
    step_seconds = (time.perf_counter() - tick) / 20
    success_key = "is_success" if "is_success" in info else "success" if "success" in info else None
    if success_key is None:
        raise UsageError(f"env '{env_id}' reports no success flag in info ('is_success' or 'success')")
    goal = obs["achieved_goal"][None]
    # Reward on reaching the goal is 0 for Fetch/Hand and 1 for PointMaze: shift it to 0.
    reward_shift = -float(np.asarray(env.unwrapped.compute_reward(goal, goal, [{}]))[0])
    info = EnvInfo(env_id=env_id, state_dim=space["observation"].shape[0], goal_dim=space["desired_goal"].shape[0],
                   action_dim=env.action_space.shape[0], max_action=float(env.action_space.high[0]),
                   horizon=env.spec.max_episode_steps, reward_shift=reward_shift, success_key=success_key,
                   has_quadrants=hasattr(env.unwrapped, "maze"), step_seconds=step_seconds)
    return env, info


# ==================================================================================================
# Networks. Every MLP comes from `mlp`: hidden layers are Linear -> LayerNorm -> ReLU.
# ==================================================================================================
def mlp(sizes: list[int], end_with_layer_norm_relu: bool = False) -> nn.Sequential:
    """Linear layers of the given sizes, LayerNorm + ReLU after each hidden one (and after the
    last too when end_with_layer_norm_relu, for outputs that must look like an encoder latent)."""
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(n_in, n_out))
        if i < len(sizes) - 2 or end_with_layer_norm_relu:
            # In place: LayerNorm's backward needs its input, not its output, so ReLU may overwrite it.
            layers += [nn.LayerNorm(n_out), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


# --- Critic (Sec. 3.4) ----------------------------------------------------------------------------
class LatentCritic(nn.Module):
    """Q(s, a, g) = -distance(e1(s, a), e2(s, g)) with both encoders into one latent space.

    A distance between latents is computed in two steps, `heads(z)` then `distance_between_heads`,
    so that a latent used in several distances (the planner's waypoints) has its heads computed once.
    Subclasses define those two steps.
    """

    def __init__(self, state_dim: int, action_dim: int, goal_dim: int, hidden: int = 256):
        super().__init__()
        # The latents end with LayerNorm + ReLU: z1 and z2 (and the planner's z_sub) live in one space.
        self.e1 = mlp([state_dim + action_dim, hidden, hidden], end_with_layer_norm_relu=True)
        self.e2 = mlp([state_dim + goal_dim, hidden, hidden], end_with_layer_norm_relu=True)

    def encode_state_action(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """z1 = e1(s, a): (B, S), (B, A) -> (B, d)."""
        return self.e1(torch.cat([state, action], -1))

    def encode_goal(self, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """z2 = e2(s, g): (B, S), (B, G) -> (B, d)."""
        return self.e2(torch.cat([state, goal], -1))

    def latent_distance(self, z_a: torch.Tensor, z_b: torch.Tensor) -> torch.Tensor:
        """d(z_a, z_b) for latents (B, d), (B, d) -> (B,); -d is the Q_theta(z_a, z_b) of Eq. (1)."""
        return self.distance_between_heads(self.heads(z_a), self.heads(z_b))

    def forward(self, state: torch.Tensor, action: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Q(s, a, g): (B,)."""
        return -self.latent_distance(self.encode_state_action(state, action), self.encode_goal(state, goal))


class MRNCritic(LatentCritic):
    """Metric Residual Network: d = d_sym + d_asym is a quasipseudometric for any weights.

    d_sym(z1, z2)  = || phi(z1) - phi(z2) ||_2                  (symmetric, a metric on phi-space)
    d_asym(z1, z2) = max_i [h_i(z1) - h_i(z2)]_+                (asymmetric residual, K heads)
    """

    def __init__(self, state_dim: int, action_dim: int, goal_dim: int, hidden: int = 256,
                 metric_dim: int = 16, asym_heads: int = 16):
        super().__init__(state_dim, action_dim, goal_dim, hidden)
        self.phi = mlp([hidden, hidden, metric_dim])
        self.h = mlp([hidden, hidden, asym_heads])

    def heads(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(phi(z), h(z)): (B, d) -> (B, metric_dim), (B, K)."""
        return self.phi(z), self.h(z)

    def distance_between_heads(self, heads_a, heads_b) -> torch.Tensor:
        (phi_a, h_a), (phi_b, h_b) = heads_a, heads_b
        d_sym = torch.linalg.vector_norm(phi_a - phi_b, dim=-1)
        d_asym = F.relu(h_a - h_b).amax(-1)
        return d_sym + d_asym


class ConcatCritic(LatentCritic):
    """Appendix F ablation, Eq. (10): Q = -softplus(f([z1; z2])), no metric structure."""

    def __init__(self, state_dim: int, action_dim: int, goal_dim: int, hidden: int = 256):
        super().__init__(state_dim, action_dim, goal_dim, hidden)
        self.f = mlp([2 * hidden, hidden, 1])

    def heads(self, z: torch.Tensor) -> torch.Tensor:
        return z  # nothing is shared between distances: f sees the pair

    def distance_between_heads(self, heads_a, heads_b) -> torch.Tensor:
        return F.softplus(self.f(torch.cat([heads_a, heads_b], -1))).squeeze(-1)


# --- Worker pi_ll(s, g) ---------------------------------------------------------------------------
def quadrant_of(raw_state):
    """Quadrant 0-3 of each state by the sign of its (x, y) position: (x >= 0) + 2 (y >= 0), as int64;
    raw_state (..., S) is a numpy array or a torch tensor (the exported worker routes inside)."""
    return (raw_state[..., 0] >= 0) * 1 + (raw_state[..., 1] >= 0) * 2


class Worker(nn.Module):
    """Deterministic goal-conditioned policy: (B, S), (B, G) -> action (B, A) in [-1, 1], in units
    of the env's max action. With experts=4 it is the quadrant ensemble of Sec. 5.4: each row is
    acted on (and so trained) by the expert of its state's quadrant only."""

    def __init__(self, state_dim: int, goal_dim: int, action_dim: int, hidden_sizes: list[int], experts: int = 1):
        super().__init__()
        self.experts = nn.ModuleList(mlp([state_dim + goal_dim, *hidden_sizes, action_dim]) for _ in range(experts))

    def forward(self, state: torch.Tensor, goal: torch.Tensor, quadrant: Optional[torch.Tensor] = None):
        x = torch.cat([state, goal], -1)
        if len(self.experts) == 1:
            return torch.tanh(self.experts[0](x))
        every_expert = torch.stack([torch.tanh(expert(x)) for expert in self.experts], 1)  # (B, 4, A)
        pick = quadrant.view(-1, 1, 1).expand(-1, 1, every_expert.shape[-1])
        return every_expert.gather(1, pick).squeeze(1)  # other experts get zero gradient from this row


# --- Planner pi_hl(z1, z_w) and decoder D_psi (Sec. 4.1) ------------------------------------------
class Planner(nn.Module):
    """z_sub = pi_hl(z1, z_w): (B, d), (B, d) -> (B, d), ending in LayerNorm + ReLU like a latent."""

    def __init__(self, latent_dim: int = 256, hidden: int = 256):
        super().__init__()
        self.net = mlp([2 * latent_dim, hidden, latent_dim], end_with_layer_norm_relu=True)

    def forward(self, z1: torch.Tensor, z_w: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([z1, z_w], -1))


class Decoder(nn.Module):
    """g = D_psi(z): (B, d) -> (B, G), a goal in normalised goal coordinates."""

    def __init__(self, latent_dim: int, goal_dim: int, hidden: int = 256):
        super().__init__()
        self.net = mlp([latent_dim, hidden, goal_dim])

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z)


# ==================================================================================================
# Replay: the normalisers of states and goals, a buffer of whole episodes, HER 'future'
# relabelling, and trajectory triplets for Eq. (2).
# ==================================================================================================
class Normaliser:
    """Running mean/std of a vector (in float64), applied as clip((clip(x) - mean) / std)."""

    def __init__(self, size: int, std_floor: float, clip_raw: float, clip_normalised: float):
        self.sum, self.sumsq, self.count = np.zeros(size), np.zeros(size), 0
        self.std_floor, self.clip_raw, self.clip_normalised = std_floor, clip_raw, clip_normalised
        self.mean, self.std = torch.zeros(size), torch.ones(size)

    def update(self, x: np.ndarray) -> None:
        x = np.clip(x.reshape(-1, self.sum.size), -self.clip_raw, self.clip_raw).astype(np.float64)
        self.sum += x.sum(0)
        self.sumsq += (x ** 2).sum(0)
        self.count += x.shape[0]
        mean = self.sum / self.count
        std = np.sqrt(np.maximum(self.std_floor ** 2, self.sumsq / self.count - mean ** 2))
        self.mean, self.std = torch.as_tensor(mean, dtype=torch.float32), torch.as_tensor(std, dtype=torch.float32)

    def __call__(self, x) -> torch.Tensor:
        x = torch.as_tensor(x, dtype=torch.float32).clamp(-self.clip_raw, self.clip_raw)
        return ((x - self.mean) / self.std).clamp(-self.clip_normalised, self.clip_normalised)

    def denormalise(self, x: torch.Tensor) -> torch.Tensor:
        """The inverse of the normalisation inside the clips: x std + mean, e.g. a decoded subgoal in
        the env's goal coordinates."""
        return x * self.std + self.mean

    def unclipped(self, x: torch.Tensor) -> torch.Tensor:
        """(x - mean) / std without the clips, the inverse of denormalise: a decoded subgoal sent in
        the env's coordinates comes back as the planner made it (to float rounding)."""
        return (x - self.mean) / self.std

    def state_dict(self) -> dict:
        return {"sum": torch.from_numpy(self.sum), "sumsq": torch.from_numpy(self.sumsq), "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.sum, self.sumsq, self.count = state["sum"].numpy().copy(), state["sumsq"].numpy().copy(), state["count"]
        if self.count:
            self.update(np.zeros((0, self.sum.size)))


class EpisodeBuffer:
    """A ring of whole episodes: state and achieved goal at t = 0..T, goal and action at t = 0..T-1."""

    def __init__(self, capacity_transitions: int, horizon: int, state_dim: int, goal_dim: int, action_dim: int):
        self.capacity, self.horizon = max(1, capacity_transitions // horizon), horizon
        T, n = horizon, self.capacity
        self.data = {"state": np.zeros((n, T + 1, state_dim), np.float32),
                     "achieved_goal": np.zeros((n, T + 1, goal_dim), np.float32),
                     "goal": np.zeros((n, T, goal_dim), np.float32),
                     "action": np.zeros((n, T, action_dim), np.float32)}
        self.size, self.next = 0, 0

    def store(self, episodes: dict) -> None:
        n = episodes["action"].shape[0]
        rows = (self.next + np.arange(n)) % self.capacity
        for key, array in self.data.items():
            array[rows] = episodes[key]
        self.next = int((self.next + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)

    def state_dict(self) -> dict:
        return {"size": self.size, "next": self.next,
                "data": {k: torch.from_numpy(v[:self.size].copy()) for k, v in self.data.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.size, self.next = state["size"], state["next"]
        for key, array in self.data.items():
            array[:self.size] = state["data"][key].numpy()


def sample_her_transitions(episodes: dict, n_episodes: int, batch_size: int, rng: np.random.Generator,
                           relabel_prob: float, reward_fn: Callable) -> dict:
    """Uniform transitions (episode, t) from the first n_episodes; with probability relabel_prob the
    goal is replaced by the achieved goal of a uniformly drawn later step t' in t+1..T of the same
    episode ('future' strategy), and every reward is recomputed by the env for the goal it ends up with."""
    T = episodes["action"].shape[1]
    episode = rng.integers(0, n_episodes, batch_size)
    t = rng.integers(0, T, batch_size)
    relabel = rng.random(batch_size) < relabel_prob
    future_t = t + 1 + (rng.random(batch_size) * (T - t)).astype(np.int64)  # in t+1 .. T
    goal = np.where(relabel[:, None], episodes["achieved_goal"][episode, future_t], episodes["goal"][episode, t])
    next_achieved = episodes["achieved_goal"][episode, t + 1]
    return {"state": episodes["state"][episode, t], "action": episodes["action"][episode, t],
            "next_state": episodes["state"][episode, t + 1], "goal": goal,
            "reward": reward_fn(next_achieved, goal).astype(np.float32),
            "episode": episode, "t": t, "future_t": np.where(relabel, future_t, -1)}


def sample_triplets(episodes: dict, n_episodes: int, batch_size: int, rng: np.random.Generator) -> dict:
    """Time steps i < j < k of one stored episode for L_Delta: span L = k - i drawn from {2..T-1},
    i uniform in [0, T - L), j uniform in i+1 .. k-1. Goals are the achieved goals at j and k."""
    T = episodes["action"].shape[1]
    episode = rng.integers(0, n_episodes, batch_size)
    span = rng.integers(2, max(T, 3), batch_size)
    i = (rng.random(batch_size) * (T - span)).astype(np.int64)
    j = i + 1 + (rng.random(batch_size) * (span - 1)).astype(np.int64)
    k = i + span
    state, action, achieved = episodes["state"], episodes["action"], episodes["achieved_goal"]
    return {"state_i": state[episode, i], "action_i": action[episode, i],
            "state_j": state[episode, j], "action_j": action[episode, j],
            "goal_j": achieved[episode, j], "goal_k": achieved[episode, k],
            "span": span.astype(np.float32), "episode": episode, "i": i, "j": j, "k": k}


# ==================================================================================================
# Losses, one function per equation.
# ==================================================================================================
def td_target(reward: torch.Tensor, next_q: torch.Tensor, gamma: float) -> torch.Tensor:
    """r + gamma Q'(s', pi'(s', g), g), clipped to the range of returns of a {-1, 0} reward."""
    return (reward + gamma * next_q).clamp(-1.0 / (1.0 - gamma), 0.0)


def trajectory_regulariser(q_ij: torch.Tensor, q_jk: torch.Tensor, q_ik: torch.Tensor, span: torch.Tensor):
    """L_Delta of Eq. (2): mean of (Q(s_i,a_i,g_j) + Q(s_j,a_j,g_k) - Q(s_i,a_i,g_k))^2 / (k - i)^2.
    Zero exactly when Q is additive along the experienced path i -> j -> k (triangle equality)."""
    return ((q_ij + q_jk - q_ik) ** 2 / span ** 2).mean()


def critic_loss(q: torch.Tensor, target: torch.Tensor, regulariser: torch.Tensor, lam: float) -> torch.Tensor:
    """Eq. (2): L_critic = L_TD + lambda L_Delta."""
    return F.mse_loss(q, target) + lam * regulariser


def worker_loss(q_of_policy: torch.Tensor, action: torch.Tensor, action_penalty: float) -> torch.Tensor:
    """Eq. (3): L_ll = -E[Q(s, pi_ll(s, g), g)], plus the authors' penalty on (a / max_action)^2."""
    return -q_of_policy.mean() + action_penalty * (action ** 2).mean()


def decoder_loss(decoded_goal: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Eq. (4): L_D = E || g - D_psi(e2(s, g)) ||^2 (mean over goal coordinates, in normalised units)."""
    return F.mse_loss(decoded_goal, goal)


# ==================================================================================================
# The planner's objective: iterative refinement (Eqs. 5-7), the N-hop sum (Eq. 8), and the
# diagnostics that check its bound (Eq. 9) on the states an evaluation visited.
# ==================================================================================================
def refine_waypoints(critic: LatentCritic, worker: Worker, planner: Planner, decoder: Decoder,
                     state: torch.Tensor, goal: torch.Tensor, hops: int, quadrant: Optional[torch.Tensor] = None,
                     *, z_goal: Optional[torch.Tensor] = None, first_context: Optional[torch.Tensor] = None):
    """Iterative subgoal refinement, Eqs. (5)-(7) with the context re-estimated at every hop (App. A.2).

    z_w^(0) = e2(s, g); for i = 1..N: z1 = e1(s, pi_ll(s, g_w)), z_w^(i) = pi_hl(z1, z_w^(i-1)),
    g_w = D(z_w^(i)), where g_w before the first hop is the final goal itself.
    state (B, S) and goal (B, G) are normalised; quadrant (B,) routes the quadrant ensemble's rows
    (None for one worker). z_goal = e2(s, g) and first_context = e1(s, pi_ll(s, g)) are optional:
    an update passes the ones it has already computed, and the result is the same without them.
    Returns the waypoints [z_w^(0), ..., z_w^(N)] (each (B, d)) and the decoded subgoal D(z_w^(N)) (B, G).
    """
    z_w = critic.encode_goal(state, goal) if z_goal is None else z_goal
    waypoints, waypoint_goal = [z_w], goal
    for hop in range(hops):
        if hop == 0 and first_context is not None:
            z1 = first_context
        else:
            z1 = critic.encode_state_action(state, worker(state, waypoint_goal, quadrant))
        z_w = planner(z1, z_w)
        waypoints.append(z_w)
        waypoint_goal = decoder(z_w)
    return waypoints, waypoint_goal


def planner_objective(critic: LatentCritic, worker: Worker, planner: Planner, decoder: Decoder,
                      state: torch.Tensor, goal: torch.Tensor, hops: int, quadrant: Optional[torch.Tensor] = None,
                      *, z_goal: Optional[torch.Tensor] = None, first_context: Optional[torch.Tensor] = None,
                      goal_heads=None) -> torch.Tensor:
    """Eq. (8): J = Q(z1, z_w^(N)) + sum_i Q(z_w^(i), z_w^(i-1)), (B,); Eq. (1) when hops = 1.

    z1 in the first term is the context re-estimated with the worker aimed at the last waypoint.
    By Eq. (9) applied N times, J <= Q(z1, z_w^(0)) for that same z1. Arguments as refine_waypoints's,
    and goal_heads = critic.heads(z_goal), optional too.
    """
    waypoints, subgoal = refine_waypoints(critic, worker, planner, decoder, state, goal, hops, quadrant,
                                          z_goal=z_goal, first_context=first_context)
    heads = [goal_heads if goal_heads is not None else critic.heads(waypoints[0])]
    heads += [critic.heads(z_w) for z_w in waypoints[1:]]  # each waypoint's heads once, used twice
    objective = sum(-critic.distance_between_heads(heads[i], heads[i - 1]) for i in range(1, hops + 1))
    z1 = critic.encode_state_action(state, worker(state, subgoal, quadrant))
    return objective - critic.distance_between_heads(critic.heads(z1), heads[-1])


@torch.no_grad()
def planner_diagnostics(agent: Agent, episodes: list[dict], max_states: int = 5000) -> dict:
    """On up to max_states states of the given episodes (evenly spaced), with the goal each was
    acted towards:
      bound_gap           mean of Q(z1^(N), z_g) - J: Eq. (9) applied N times says it is >= 0 for an
                          MRN critic, and 0 when the waypoints lie on a geodesic;
      subgoal_to_goal     mean distance of the decoded subgoal D(z_w^(N)) planned from that state,
      subgoal_to_achieved from the goal and from the achieved goal of that state, in the env's units."""
    s, critic = agent.s, agent.critic
    raw_state = np.concatenate([e["state"][:, :-1].reshape(-1, e["state"].shape[-1]) for e in episodes])
    raw_goal = np.concatenate([e["goal"].reshape(-1, e["goal"].shape[-1]) for e in episodes])
    achieved = np.concatenate([e["achieved_goal"][:, :-1].reshape(-1, e["goal"].shape[-1]) for e in episodes])
    pick = np.linspace(0, len(raw_state) - 1, min(max_states, len(raw_state))).astype(np.int64)
    raw_state, raw_goal, achieved = raw_state[pick], raw_goal[pick], achieved[pick]
    state, goal, quadrant = agent.state_norm(raw_state), agent.goal_norm(raw_goal), agent.quadrant(raw_state)
    networks = (critic, agent.worker, agent.planner, agent.decoder)
    objective = planner_objective(*networks, state, goal, s.hops, quadrant)
    _, subgoal = refine_waypoints(*networks, state, goal, s.hops, quadrant)  # as Agent.plan makes it
    z1 = critic.encode_state_action(state, agent.worker(state, subgoal, quadrant))  # J's z1^(N)
    direct_q = -critic.latent_distance(z1, critic.encode_goal(state, goal))
    raw_subgoal = agent.goal_norm.denormalise(subgoal).numpy()
    return {"bound_gap": float((direct_q - objective).mean()),
            "subgoal_to_goal": float(np.linalg.norm(raw_subgoal - raw_goal, axis=-1).mean()),
            "subgoal_to_achieved": float(np.linalg.norm(raw_subgoal - achieved, axis=-1).mean())}


# ==================================================================================================
# The agent: networks, target nets, optimisers and normalisers; acting (Algorithms 2-3); one
# update (Algorithm 1 lines 7-19) as four optimisation steps.
# ==================================================================================================
@contextlib.contextmanager
def frozen(*modules: nn.Module):
    """Temporarily stop gradients into the modules' parameters (Algorithm 1, lines 11-16). Graphs
    built inside still pass gradients *through* the modules, but compute none *for* them."""
    params = [p for m in modules for p in m.parameters()]
    previous = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, flag in zip(params, previous):
            p.requires_grad_(flag)


class Agent:
    """The hierarchical agent (agent='hier') or the flat baseline (agent='flat', which acts and trains
    without planner and decoder): the MRN critic, worker, planner and decoder with one Adam each, the
    target nets of critic and worker, and the normalisers of states and goals."""

    def __init__(self, s: Settings, info: EnvInfo):
        self.s, self.info = s, info
        S, G, A, H = info.state_dim, info.goal_dim, info.action_dim, s.hidden
        if s.critic == "mrn":
            self.critic = MRNCritic(S, A, G, H, s.metric_dim, s.asym_heads)
        else:
            self.critic = ConcatCritic(S, A, G, H)
        hidden = [s.small_hidden] if s.worker != "capable" else [s.capable_hidden] * s.capable_layers
        self.worker = Worker(S, G, A, hidden, experts=4 if s.worker == "quadrants" else 1)
        self.planner = Planner(H, H)
        self.decoder = Decoder(H, G, H)
        self.critic_target = self._frozen_copy(self.critic)
        self.worker_target = self._frozen_copy(self.worker)
        # fused: one kernel per step instead of a dozen small ops per parameter tensor (same maths).
        self.optimisers = {name: torch.optim.Adam(getattr(self, name).parameters(), lr=s.lr, fused=True)
                           for name in ["critic", "worker", "planner", "decoder"]}
        self.state_norm = Normaliser(S, s.std_floor, s.clip_obs, s.clip_normalised)
        self.goal_norm = Normaliser(G, s.std_floor, s.clip_obs, s.clip_normalised)
        self.hierarchical = s.agent == "hier"

    @staticmethod
    def _frozen_copy(module: nn.Module) -> nn.Module:
        target = copy.deepcopy(module)
        for p in target.parameters():
            p.requires_grad_(False)  # targets only ever run forward
        return target

    def quadrant(self, raw_state: np.ndarray) -> Optional[torch.Tensor]:
        return torch.from_numpy(quadrant_of(raw_state)) if self.s.worker == "quadrants" else None

    # --- Acting: Algorithm 3 (Algorithm 2 is hops = 1); flat: a = pi_ll(s, g) ---------------------
    @torch.no_grad()
    def plan(self, raw_state: np.ndarray, raw_goal: np.ndarray) -> torch.Tensor:
        """Alg. 3 lines 4-12: the decoded subgoal D(z_w^(N)) (n, G) for the worker, in its input units
        (normalised goal coordinates). It goes to the worker as it is, as in the planner's objective
        (Eq. 8): a clamp to the range of the worker's training goals would make acting differ from
        what the planner optimises (tutorial Sec. 8, item 2)."""
        state, goal, quadrant = self.state_norm(raw_state), self.goal_norm(raw_goal), self.quadrant(raw_state)
        return refine_waypoints(self.critic, self.worker, self.planner, self.decoder,
                                state, goal, self.s.hops, quadrant)[1]

    @torch.no_grad()
    def act(self, raw_state: np.ndarray, raw_goal: np.ndarray, rng: Optional[np.random.Generator] = None,
            subgoal: Optional[torch.Tensor] = None):
        """Actions (n, A) in [-1, 1] for a batch of envs; with rng, the collection noise is added.
        Hierarchical: towards `subgoal`, a `plan` made earlier (--replan-every, --plan-delay), or
        towards one planned now from raw_state when none is given."""
        state, goal, quadrant = self.state_norm(raw_state), self.goal_norm(raw_goal), self.quadrant(raw_state)
        if self.hierarchical:
            goal = self.plan(raw_state, raw_goal) if subgoal is None else subgoal
        action = self.worker(state, goal, quadrant).numpy()  # Alg. 3 line 13
        if rng is None:
            return action
        action = np.clip(action + self.s.action_noise * rng.standard_normal(action.shape), -1.0, 1.0)
        random = rng.random(action.shape[0]) < self.s.random_action_prob
        return np.where(random[:, None], rng.uniform(-1.0, 1.0, action.shape), action).astype(np.float32)

    def update_normalisers(self, episodes: dict, rng: np.random.Generator, reward_fn) -> None:
        """Statistics from HER-relabelled samples of the episodes just stored, as the authors do."""
        n, T = episodes["action"].shape[:2]
        sample = sample_her_transitions(episodes, n, n * T, rng, self.s.relabel_prob, reward_fn)
        self.state_norm.update(sample["state"])
        self.goal_norm.update(sample["goal"])

    # --- One update, Algorithm 1 lines 7-16: four steps in the authors' order -------------------------
    def update(self, batch: dict, triplets: Optional[dict]) -> dict:
        """One update of every network on a HER minibatch (and regulariser triplets when lambda > 0):
        critic, decoder, planner, worker, each step seeing the ones before it. Returns the losses."""
        state, next_state = self.state_norm(batch["state"]), self.state_norm(batch["next_state"])
        goal, action = self.goal_norm(batch["goal"]), torch.from_numpy(batch["action"])
        reward = torch.from_numpy(batch["reward"])
        quadrant, next_quadrant = self.quadrant(batch["state"]), self.quadrant(batch["next_state"])

        losses = self.critic_step(state, action, reward, next_state, next_quadrant, goal, triplets)  # line 9
        # e2(s, g) of the updated critic feeds the decoder, the worker's Q and the planner's z_w^(0).
        with torch.no_grad():
            z_goal = self.critic.encode_goal(state, goal)
            goal_heads = self.critic.heads(z_goal)
        if self.hierarchical:
            losses |= self.decoder_step(z_goal, goal)  # lines 14-16
        with frozen(self.critic):
            # Line 10's forward pass, on HER goals only, never planner subgoals. Its latent
            # z1 = e1(s, pi_ll(s, g)) is also the planner's first context, without gradient (App. A.2).
            policy_action = self.worker(state, goal, quadrant)
            z1 = self.critic.encode_state_action(state, policy_action)
            if self.hierarchical:
                losses |= self.planner_step(state, goal, quadrant, z_goal, goal_heads, z1.detach())  # lines 11-13
            # After the planner step, which used the worker as it was before this update.
            losses |= self.worker_step(policy_action, z1, goal_heads)  # line 10
        return losses

    def critic_step(self, state, action, reward, next_state, next_quadrant, goal, triplets: Optional[dict]) -> dict:
        """Algorithm 1 line 9: one step on Eq. (2), L_TD + lambda L_Delta. One forward for the TD batch
        and the two online triplet terms, one target forward for the TD bootstrap and the target term."""
        s, gamma, B = self.s, self.s.gamma, state.shape[0]
        with torch.no_grad():
            next_action = self.worker_target(next_state, goal, next_quadrant)
            if triplets is not None:
                state_i, state_j = self.state_norm(triplets["state_i"]), self.state_norm(triplets["state_j"])
                action_i, action_j = torch.from_numpy(triplets["action_i"]), torch.from_numpy(triplets["action_j"])
                goal_j, goal_k = self.goal_norm(triplets["goal_j"]), self.goal_norm(triplets["goal_k"])
                target_q = self.critic_target(torch.cat([next_state, state_i]), torch.cat([next_action, action_i]),
                                              torch.cat([goal, goal_k]))
                next_q, q_ik = target_q[:B], target_q[B:]
                # Detached target critic for the long edge i -> k, clipped like a TD target: the
                # regulariser moves the two short edges towards the (slower-moving) direct one.
                q_ik = q_ik.clamp(-1.0 / (1.0 - gamma), 0.0)
            else:
                next_q = self.critic_target(next_state, next_action, goal)
            y = td_target(reward, next_q, gamma)
        if triplets is not None:
            q_all = self.critic(torch.cat([state, state_i, state_j]), torch.cat([action, action_i, action_j]),
                                torch.cat([goal, goal_j, goal_k]))
            q, q_ij, q_jk = q_all[:B], q_all[B:2 * B], q_all[2 * B:]  # (B,) each
            l_delta = trajectory_regulariser(q_ij, q_jk, q_ik, torch.from_numpy(triplets["span"]))
        else:
            q = self.critic(state, action, goal)
            l_delta = torch.zeros(())
        l_critic = critic_loss(q, y, l_delta, s.lam)
        self._step("critic", l_critic)
        return {"critic_loss": l_critic.detach(), "td_loss": (l_critic - s.lam * l_delta).detach(),
                "reg_loss": l_delta.detach()}

    def decoder_step(self, z_goal: torch.Tensor, goal: torch.Tensor) -> dict:
        """Algorithm 1 lines 14-16: one step on Eq. (4). e2 is frozen because z_goal comes without gradient."""
        l_decoder = decoder_loss(self.decoder(z_goal), goal)
        self._step("decoder", l_decoder)
        return {"decoder_loss": l_decoder.detach()}

    def planner_step(self, state, goal, quadrant, z_goal, goal_heads, first_context) -> dict:
        """Algorithm 1 lines 11-13: one ascent step on Eq. (8), with critic, worker and decoder frozen:
        the planner is moved through them, never they by it (the decoupling)."""
        with frozen(self.critic, self.worker, self.decoder):
            objective = planner_objective(self.critic, self.worker, self.planner, self.decoder, state, goal,
                                          self.s.hops, quadrant, z_goal=z_goal, first_context=first_context,
                                          goal_heads=goal_heads)
        l_planner = -objective.mean()
        self._step("planner", l_planner)
        return {"planner_loss": l_planner.detach()}

    def worker_step(self, policy_action: torch.Tensor, z1: torch.Tensor, goal_heads) -> dict:
        """Algorithm 1 line 10: one step on Eq. (3), -Q(s, pi_ll(s, g), g) plus the authors' action
        penalty, given the worker's action and its z1 from a forward pass through the frozen critic."""
        q_policy = -self.critic.distance_between_heads(self.critic.heads(z1), goal_heads)  # (B,)
        l_worker = worker_loss(q_policy, policy_action, self.s.action_penalty)
        self._step("worker", l_worker)
        return {"worker_loss": l_worker.detach(),
                "action_penalty": (l_worker + q_policy.mean()).detach()}  # the part of l_worker that is not -Q

    def _step(self, name: str, loss: torch.Tensor) -> None:
        optimiser = self.optimisers[name]
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()

    @torch.no_grad()
    def update_targets(self) -> None:
        """Algorithm 1 lines 17-19: theta' <- rho theta' + (1 - rho) theta, for critic and worker."""
        for net, target in [(self.critic, self.critic_target), (self.worker, self.worker_target)]:
            for p, p_target in zip(net.parameters(), target.parameters()):
                p_target.mul_(self.s.rho).add_(p, alpha=1.0 - self.s.rho)

    # --- What a checkpoint holds -------------------------------------------------------------------
    ACTING_NETWORKS = ["critic", "worker", "planner", "decoder"]  # what acting (Alg. 3) reads
    NETWORKS = ACTING_NETWORKS + ["critic_target", "worker_target"]

    def state_dict(self, with_training_state: bool = True) -> dict:
        """Everything, or (with_training_state=False) what acting needs: no targets, no optimisers."""
        names = self.NETWORKS if with_training_state else self.ACTING_NETWORKS
        state = {"networks": {n: getattr(self, n).state_dict() for n in names},
                 "normalisers": {"state": self.state_norm.state_dict(), "goal": self.goal_norm.state_dict()}}
        if with_training_state:
            state["optimisers"] = {n: o.state_dict() for n, o in self.optimisers.items()}
        return state

    def load_state_dict(self, state: dict) -> None:
        """A state without targets (an agent file) sets each target to its network."""
        for name in self.NETWORKS:
            saved = state["networks"].get(name) or state["networks"][name.removesuffix("_target")]
            getattr(self, name).load_state_dict(saved)
        self.state_norm.load_state_dict(state["normalisers"]["state"])
        self.goal_norm.load_state_dict(state["normalisers"]["goal"])
        if "optimisers" in state:
            for name, optimiser in self.optimisers.items():
                optimiser.load_state_dict(state["optimisers"][name])


# ==================================================================================================
# Training (Algorithm 1): collection, evaluation, and the loop of epochs and cycles.
# ==================================================================================================
def subgoal_planned_at(t: int, replan_every: int, plan_delay: int) -> int:
    """The step whose state the worker's subgoal at step t was planned from: plans are made at steps
    0, K, 2K, ... and each reaches the worker plan_delay steps later. Steps before the first plan has
    arrived (t < plan_delay) act on step 0's plan, delayed by t < plan_delay only: optimistic."""
    return replan_every * (max(t - plan_delay, 0) // replan_every)


def run_episodes(agent: Agent, envs, info: EnvInfo, rng: np.random.Generator, explore: bool,
                 replan_every: int = 1, plan_delay: int = 0) -> tuple[dict, np.ndarray]:
    """One episode in each env of the vector env, side by side. A hierarchical agent plans a subgoal
    every replan_every steps, and the worker acts on the one planned plan_delay steps before (1 and
    0: a plan at every step, Algorithm 3). Returns the episodes (arrays with a leading env axis) and
    each episode's success flag at its last step."""
    n, T = envs.num_envs, info.horizon
    episodes = {"state": np.zeros((n, T + 1, info.state_dim), np.float32),
                "achieved_goal": np.zeros((n, T + 1, info.goal_dim), np.float32),
                "goal": np.zeros((n, T, info.goal_dim), np.float32),
                "action": np.zeros((n, T, info.action_dim), np.float32)}
    obs, _ = envs.reset(seed=[int(x) for x in rng.integers(0, 2 ** 31 - 1, n)])
    step_info, subgoals = {}, {}  # subgoals: the plan made at each replanning step, in the worker's units
    for t in range(T):
        episodes["state"][:, t], episodes["achieved_goal"][:, t] = obs["observation"], obs["achieved_goal"]
        episodes["goal"][:, t] = obs["desired_goal"]
        subgoal = None
        if agent.hierarchical:
            if t % replan_every == 0:
                subgoals[t] = agent.plan(obs["observation"], obs["desired_goal"])
            # A device would receive this subgoal in the env's goal units (denormalised) and normalise it
            # back without the clips (as the exported worker does): the same numbers to float rounding.
            # It is kept in the worker's units so that K = 1, D = 0 is Algorithm 3 to the last bit.
            subgoal = subgoals[subgoal_planned_at(t, replan_every, plan_delay)]
        action = agent.act(obs["observation"], obs["desired_goal"], rng if explore else None, subgoal)
        episodes["action"][:, t] = action
        obs, _, _, _, step_info = envs.step(action * info.max_action)
    episodes["state"][:, T], episodes["achieved_goal"][:, T] = obs["observation"], obs["achieved_goal"]
    return episodes, np.asarray(step_info[info.success_key], dtype=np.float64)


def evaluate(agent: Agent, envs, info: EnvInfo, n_episodes: int, rng: np.random.Generator,
             episodes_out: Optional[list] = None) -> float:
    """Success rate of n_episodes deterministic episodes (no exploration noise); a hierarchy plans
    every agent.s.replan_every steps and acts on plans agent.s.plan_delay steps old. The episodes
    themselves are appended to episodes_out when one is given."""
    successes = []
    while len(successes) < n_episodes:
        episodes, success = run_episodes(agent, envs, info, rng, explore=False, replan_every=agent.s.replan_every,
                                         plan_delay=agent.s.plan_delay)
        successes += list(success)
        if episodes_out is not None:
            episodes_out.append(episodes)
    return float(np.mean(successes[:n_episodes])) if n_episodes else float("nan")


@contextlib.contextmanager
def acting_flat(agent: Agent):
    """Let a hierarchical agent act as the flat baseline does, a = pi_ll(s, g), for a while."""
    hierarchical, agent.hierarchical = agent.hierarchical, False
    try:
        yield
    finally:
        agent.hierarchical = hierarchical


# The settings each log row records besides the counters (lam: the lambda in effect).
LOGGED_SETTINGS = ["env", "agent", "worker", "critic", "hops", "lam", "seed", "cycles", "episodes", "batch_size",
                   "eval_episodes", "precision", "preset", "flat_acting_every", "replan_every", "plan_delay"]


class Trainer:
    """Algorithm 1 and what a run of it holds: the agent, the replay buffer, the random-number
    generator, the counters and the log rows, all saved in every checkpoint."""

    def __init__(self, s: Settings):
        self.s = s = dataclasses.replace(s, precision=resolve_precision(s.precision, s.batch_size))
        self.env, self.info = probe_env(s.env)
        if s.worker == "quadrants" and not self.info.has_quadrants:
            self.env.close()
            raise UsageError(f"--worker quadrants routes by the sign of the (x, y) position of a maze; "
                             f"'{s.env}' is not a maze env (try PointMaze_Medium_Diverse_GR-v3)")
        torch.manual_seed(s.seed)
        self.rng = np.random.default_rng(s.seed)
        self.agent = Agent(s, self.info)
        use_matmul_precision(self.agent, s.precision)  # fp32: no change; bf16: hidden products only
        self.buffer = EpisodeBuffer(s.buffer_size, self.info.horizon, self.info.state_dim,
                                    self.info.goal_dim, self.info.action_dim)
        compute_reward, shift = self.env.unwrapped.compute_reward, self.info.reward_shift
        self.reward_fn = lambda achieved, goal: np.asarray(compute_reward(achieved, goal, None), np.float64) + shift
        self.epoch, self.env_steps, self.updates, self.wall_seconds = 0, 0, 0, 0.0
        self.log_rows: list[dict] = []  # one per finished epoch, also kept in the checkpoint
        self.provenance = code_provenance()  # which code made this run's rows and checkpoints
        self.envs = self.eval_envs = None

    def train(self, after_cycle: Callable[[int, dict], None] = lambda cycle, loss_sums: None,
              after_epoch: Callable[[dict], bool] = lambda row: False) -> list[dict]:
        """Algorithm 1 from the current epoch to s.epochs: per epoch, cycles of collecting then
        updating, then an evaluation and the epoch's log row. The runner's hooks: after_cycle(cycle,
        loss_sums) after each cycle, after_epoch(row) after each epoch, which stops the run by
        returning True. Returns the log rows."""
        self.open_envs()
        while self.epoch < self.s.epochs:  # line 4
            started, seconds, loss_sums = time.perf_counter(), {}, {}
            for cycle in range(1, self.s.cycles + 1):
                with timed(seconds, "collect"):
                    self.collect_cycle()  # line 5
                with timed(seconds, "update"):
                    self.update_cycle(loss_sums)  # lines 6-19
                after_cycle(cycle, loss_sums)
            with timed(seconds, "eval"), torch_threads(1):
                evaluation = self.evaluate_epoch()
            seconds["epoch"] = time.perf_counter() - started
            self.epoch, self.wall_seconds = self.epoch + 1, self.wall_seconds + seconds["epoch"]
            self.log_rows.append(self.log_row(loss_sums, evaluation, seconds))
            if after_epoch(self.log_rows[-1]):
                break
        return self.log_rows

    def collect_cycle(self) -> None:
        """Line 5: one episode in each env with the current policies and exploration noise, stored;
        the normalisers take their statistics from it."""
        with torch_threads(1):  # acting is tiny matmuls; leave the other cores to the envs
            episodes, _ = run_episodes(self.agent, self.envs, self.info, self.rng, explore=True,
                                       replan_every=self.s.replan_every)
        self.buffer.store(episodes)
        self.agent.update_normalisers(episodes, self.rng, self.reward_fn)
        self.env_steps += self.s.episodes * self.info.horizon

    def update_cycle(self, loss_sums: dict) -> dict:
        """Lines 6-19: s.updates updates, each on a HER minibatch (lines 7-8) and, when lambda > 0,
        regulariser triplets; then the target nets' Polyak step (lines 17-19), once per cycle as the
        authors do. Adds every update's losses to loss_sums; returns the last update's."""
        s, losses = self.s, {}
        for _ in range(s.updates):
            batch = sample_her_transitions(self.buffer.data, self.buffer.size, s.batch_size, self.rng,
                                           s.relabel_prob, self.reward_fn)
            triplets = (sample_triplets(self.buffer.data, self.buffer.size, s.batch_size, self.rng)
                        if s.lam > 0 else None)
            losses = self.agent.update(batch, triplets)
            for key, value in losses.items():
                loss_sums[key] = loss_sums.get(key, 0.0) + value
            self.updates += 1
        self.agent.update_targets()
        return losses

    def log_row(self, loss_sums: dict, evaluation: dict, seconds: dict) -> dict:
        """The epoch's row of the log: counters, success, mean losses, timings, diagnostics, and the
        settings and code that make the run, so that a log read alone says which run it is."""
        s, n_updates = self.s, max(1, self.s.cycles * self.s.updates)
        return {"epoch": self.epoch, "env_steps": self.env_steps, "updates": self.updates,
                "success_rate": evaluation["success_rate"],
                **{k: float(loss_sums.get(k, float("nan"))) / n_updates
                   for k in ["critic_loss", "td_loss", "reg_loss", "worker_loss", "action_penalty",
                             "planner_loss", "decoder_loss"]},
                **{f"{part}_seconds": seconds.get(part, 0.0) for part in ["collect", "update", "eval", "epoch"]},
                "wall_seconds": self.wall_seconds,
                **{k: v for k, v in evaluation.items() if k != "success_rate"},
                **{k: getattr(s, k) for k in LOGGED_SETTINGS}, "updates_per_cycle": s.updates,
                **self.provenance}

    def evaluate_epoch(self) -> dict:
        """The epoch's success rate and, for the hierarchical agent, what its planner contributes:
        the same evaluation episodes (same seeds) acted flat, a = pi_ll(s, g), and the diagnostics
        of `planner_diagnostics` on the states the planner acted from. The flat-acting evaluation runs
        at epochs that are multiples of s.flat_acting_every; its column is empty at the others."""
        s = self.s
        seed = [s.seed, self.epoch, 1]  # evaluation never moves self.rng
        episodes: list[dict] = []
        result = {"success_rate": evaluate(self.agent, self.eval_envs, self.info, s.eval_episodes,
                                           np.random.default_rng(seed), episodes)}
        result.update(dict.fromkeys(["success_rate_flat_acting", "bound_gap", "subgoal_to_goal", "subgoal_to_achieved"]))
        if self.agent.hierarchical and s.eval_episodes:
            # Not at the last epoch as such: a resume may change --epochs, and its rows must be the ones
            # the uninterrupted run logs.
            if s.flat_acting_every and (self.epoch + 1) % s.flat_acting_every == 0:
                with acting_flat(self.agent):  # a second evaluation as long as the first: not every epoch
                    result["success_rate_flat_acting"] = evaluate(self.agent, self.eval_envs, self.info,
                                                                  s.eval_episodes, np.random.default_rng(seed))
            result.update(planner_diagnostics(self.agent, episodes))
        return result

    def open_envs(self) -> None:
        self.envs, self.eval_envs = (self.envs, self.eval_envs) if self.envs else make_envs(self.info, self.s)

    def close(self) -> None:
        close_envs(self.envs, self.eval_envs, self.env)  # the probe env too; reward_fn needs no open env

    # --- Resumable state ---------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "provenance": self.provenance,
                "settings": dataclasses.asdict(self.s), "env_info": dataclasses.asdict(self.info),
                "agent": self.agent.state_dict(),
                "training": {"epoch": self.epoch, "env_steps": self.env_steps, "updates": self.updates,
                             "wall_seconds": self.wall_seconds, "log_rows": self.log_rows,
                             "buffer": self.buffer.state_dict(),
                             "numpy_rng": self.rng.bit_generator.state, "torch_rng": torch.get_rng_state()}}

    def load_state_dict(self, state: dict) -> None:
        self.agent.load_state_dict(state["agent"])
        training = state["training"]
        self.epoch, self.env_steps = training["epoch"], training["env_steps"]
        self.updates, self.wall_seconds = training["updates"], training["wall_seconds"]
        self.log_rows = list(training["log_rows"])
        self.buffer.load_state_dict(training["buffer"])
        self.rng.bit_generator.state = training["numpy_rng"]
        torch.set_rng_state(training["torch_rng"])


# ##################################################################################################
# Everything below runs the method; read above to learn it.
# ##################################################################################################


# ==================================================================================================
# Threads, clocks and vector envs.
# ==================================================================================================
def available_cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def update_threads(s: Settings) -> int:
    return s.threads if s.threads > 0 else available_cores()


@contextlib.contextmanager
def torch_threads(n: int):
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


@contextlib.contextmanager
def timed(seconds: dict, part: str):
    """Add the seconds spent inside the block to seconds[part]."""
    tick = time.perf_counter()
    try:
        yield
    finally:
        seconds[part] = seconds.get(part, 0.0) + time.perf_counter() - tick


def make_env(env_id: str):
    """One env. In an AsyncVectorEnv worker, Ctrl-C is left to the main process, which ends the workers."""
    if multiprocessing.parent_process() is not None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    return import_gymnasium().make(env_id)


def make_envs(info: EnvInfo, s: Settings):
    """The collection and the evaluation vector envs. Autoreset is off: run_episodes resets, with seeds
    it draws, at the start of each batch of episodes. sync evaluates up to 100 episodes side by side,
    which amortises acting; async evaluates on the collection envs. Async workers are spawned on every
    OS: a forked one would inherit its siblings' pipes and outlive a killed main process."""
    gym, make = import_gymnasium(), functools.partial(make_env, info.env_id)
    off = gym.vector.AutoresetMode.DISABLED
    if s.vector == "async":
        envs = gym.vector.AsyncVectorEnv([make] * s.episodes, autoreset_mode=off, context="spawn",
                                         max_concurrency=available_cores())
        return envs, envs
    envs = gym.vector.SyncVectorEnv([make] * s.episodes, autoreset_mode=off)
    if s.eval_episodes <= s.episodes:
        return envs, envs
    return envs, gym.vector.SyncVectorEnv([make] * min(s.eval_episodes, 100), autoreset_mode=off)


def close_envs(*envs) -> None:
    """Close each env once, whatever state an interrupt left it in. An AsyncVectorEnv stopped inside a
    step may hang in a graceful close, so its workers, which hold nothing worth saving, are terminated."""
    for env in {id(e): e for e in envs if e is not None}.values():
        with warnings.catch_warnings(), contextlib.suppress(Exception):
            warnings.simplefilter("ignore")
            env.close(terminate=True) if hasattr(env, "processes") else env.close()


# ==================================================================================================
# Precision: bf16 matrix products where the CPU computes them in hardware (Intel AMX, AVX512-BF16)
# and they pay for the run's batch, fp32 elsewhere.
# Only the hidden layers' products are rounded. Q spans [-1/(1-gamma), 0] = [-50, 0] and bf16 keeps 8
# significant bits (values near -30 are 0.125 apart, the size of the TD errors the critic learns
# from), so heads, distances, Q, targets, losses, normalisers, Polyak averaging and Adam stay fp32.
# ==================================================================================================
class BF16Linear(nn.Linear):
    """A hidden layer (a LayerNorm follows, renormalising the rounded output): its product in bf16.
    The fp32 weights, their gradients and the optimiser state are untouched."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x.to(torch.bfloat16), self.weight.to(torch.bfloat16), self.bias.to(torch.bfloat16))


class FP32Linear(nn.Linear):
    """An output layer (MRN heads, concat's f, decoder, the worker's action): an fp32 product."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x.float(), self.weight, self.bias)


def use_matmul_precision(agent: Agent, precision: str) -> None:
    """Under bf16, every Linear that a LayerNorm follows becomes a BF16Linear, every other one an
    FP32Linear. Classes change in place: parameters, optimisers and checkpoints are as in fp32."""
    if precision != "bf16":
        return
    for block in (m for name in agent.NETWORKS for m in getattr(agent, name).modules()):
        if isinstance(block, nn.Sequential):
            for i, layer in enumerate(block):
                if type(layer) is nn.Linear:
                    hidden = i + 1 < len(block) and isinstance(block[i + 1], nn.LayerNorm)
                    layer.__class__ = BF16Linear if hidden else FP32Linear


def cpu_flags(cpuinfo: str = "/proc/cpuinfo") -> set[str]:
    """The CPU's feature flags, as Linux lists them; none elsewhere (no detection: fp32)."""
    try:
        with open(cpuinfo) as f:
            return next((set(line.split()) for line in f if line.startswith("flags")), set())
    except OSError:
        return set()


def cpu_has_amx_bf16(cpuinfo: str = "/proc/cpuinfo") -> bool:
    return "amx_bf16" in cpu_flags(cpuinfo)  # Intel's bf16 matrix engine (Sapphire Rapids and later)


def cpu_has_bf16_products(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """AMX-BF16, or AVX512-BF16's dot products (AMD Zen 4 and later, Intel Cooper Lake and later).
    Without either, bf16 products are emulated, ~50x slower than fp32."""
    return bool({"amx_bf16", "avx512_bf16"} & cpu_flags(cpuinfo))


BF16_MIN_BATCH_WITHOUT_AMX = 256  # AVX512-BF16's dot products pay from here (resolve_precision)


def resolve_precision(precision: str, batch_size: int, flags: set[str] | None = None) -> str:
    """auto: bf16 where the CPU's bf16 products make this run faster, else fp32. The choice is a
    function of the CPU's flags and the batch, never of the load, so a run's precision is known
    before it starts (and is recorded in its log and checkpoint). Measured on two cores, hierarchy,
    small worker (results/README.md, "Speed"):
    - AMX-BF16 (Intel Sapphire Rapids and later): bf16 at every batch. FetchPush epoch 211 s, not 276.
    - AVX512-BF16 without AMX (AMD Zen 4 and later): bf16 from batch 256. FetchPush epoch (batch
      1024) 280 s, not 440; PointMaze at the laptop preset (batch 256) 26 s, not 32. Below 256 the
      update is no faster (batch 128: 28.5 ms against 29.9; 64: 22.9 against 21.9).
    - neither: fp32, as bf16 products are emulated, ~50x slower.
    bf16 learned as fp32 did in an A/B of 3 seeds per precision on FetchPush and PointMaze, on AMX;
    AVX512-BF16 rounds the products as AMX does, up to the order of fp32 additions
    (results/README.md, "Precision")."""
    if precision != "auto":
        return precision
    flags = cpu_flags() if flags is None else flags
    if "amx_bf16" in flags or ("avx512_bf16" in flags and batch_size >= BF16_MIN_BATCH_WITHOUT_AMX):
        return "bf16"
    return "fp32"


# ==================================================================================================
# Progress, and the loop that writes a run's files after each epoch.
# ==================================================================================================
def format_duration(seconds: float) -> str:
    minutes, seconds = divmod(int(max(0.0, seconds)), 60)
    return f"{minutes // 60}h{minutes % 60:02d}m" if minutes >= 60 else f"{minutes}m{seconds:02d}s"


class Progress:
    """On a terminal, a tqdm bar of the epoch's cycles on stderr; otherwise (a pipe, nohup, CI, or no
    tqdm) a plain line on stdout at most once a minute. Also the --minutes clock: this process's
    training time as wall_seconds counts it, so that a run stopped by --minutes M logs M more minutes."""

    PLAIN_EVERY_SECONDS = 60.0

    def __init__(self, trainer: Trainer):
        self.trainer, s = trainer, trainer.s
        self.epoch_started, self.updates_at_start = time.perf_counter(), trainer.updates
        self.wall_seconds_at_start, self.epoch_seconds, self.last_line = trainer.wall_seconds, None, -math.inf
        print(f"mhrl: {s.env} | {s.agent} agent, {s.worker} worker, {s.critic} critic, hops {s.hops}, "
              f"lambda {s.lam:g} | {s.precision} products | torch threads {update_threads(s)} | {s.preset} preset, "
              f"epoch {trainer.epoch + 1}/{s.epochs}: {s.cycles} cycles x ({s.episodes} episodes, {s.updates} "
              f"updates of {s.batch_size})" + (f" | stop after {s.minutes:g} min" if s.minutes else ""), flush=True)
        self.bar = None
        if sys.stderr.isatty():
            with contextlib.suppress(ImportError):
                from tqdm import tqdm
                self.bar = tqdm(total=s.cycles, file=sys.stderr, leave=False, dynamic_ncols=True, mininterval=0)

    def cycle_done(self, cycle: int, loss_sums: dict) -> None:
        trainer, s, now = self.trainer, self.trainer.s, time.perf_counter()
        in_epoch, updates = now - self.epoch_started, trainer.updates - self.updates_at_start
        epoch_eta, per_epoch = in_epoch / cycle * (s.cycles - cycle), self.epoch_seconds or in_epoch / cycle * s.cycles
        epochs_after = s.epochs - trainer.epoch - 1
        if s.minutes:  # the run ends at the first epoch end after the limit
            left = 60 * s.minutes - self.trained_seconds() - in_epoch - epoch_eta
            epochs_after = min(epochs_after, max(0, math.ceil(left / per_epoch)))
        means = " ".join(f"{k[:-5]} {float(loss_sums[k]) / max(updates, 1):.3g}"
                         for k in ["critic_loss", "worker_loss", "planner_loss"] if k in loss_sums)
        status = (f"env steps {trainer.env_steps} | {updates / max(in_epoch, 1e-9):.1f} updates/s | {means} | "
                  f"epoch ETA {format_duration(epoch_eta)} | "
                  f"run ETA {format_duration(epoch_eta + epochs_after * per_epoch)}")
        if self.bar is not None:
            self.bar.set_description_str(f"epoch {trainer.epoch + 1}/{s.epochs}", refresh=False)
            self.bar.set_postfix_str(status, refresh=False)
            self.bar.update(cycle - self.bar.n)
        elif now - self.last_line >= self.PLAIN_EVERY_SECONDS:
            self.last_line = now
            print(f"  epoch {trainer.epoch + 1}/{s.epochs} cycle {cycle}/{s.cycles} | {status}", flush=True)

    def epoch_done(self, row: dict) -> None:
        if self.bar is not None:
            self.bar.clear()  # the epoch's line stays on screen above the bar
        print(f"epoch {row['epoch']:3d}/{self.trainer.s.epochs} | env steps {row['env_steps']:9d} | success "
              f"{row['success_rate']:.3f} | critic {row['critic_loss']:.4f} | {row['epoch_seconds']:6.1f} s (collect "
              f"{row['collect_seconds']:.1f}, update {row['update_seconds']:.1f}, eval {row['eval_seconds']:.1f})",
              flush=True)

    def trained_seconds(self) -> float:
        return self.trainer.wall_seconds - self.wall_seconds_at_start

    def out_of_time(self) -> bool:
        """At each epoch end, after its files: start the next epoch's clock; stop for --minutes?"""
        trainer, s, now = self.trainer, self.trainer.s, time.perf_counter()
        self.epoch_seconds, self.epoch_started, self.updates_at_start = now - self.epoch_started, now, trainer.updates
        stop = bool(s.minutes) and self.trained_seconds() >= 60 * s.minutes and trainer.epoch < s.epochs
        if self.bar is not None:
            self.bar.close() if stop else self.bar.reset()
        if stop:
            print(f"mhrl: stopping after epoch {trainer.epoch}: --minutes {s.minutes:g} reached "
                  f"({self.trained_seconds() / 60:.1f} min)" + (f"; continue with --resume {s.save}" if s.save else ""),
                  flush=True)
        return stop


def run(trainer: Trainer) -> None:
    """Train with progress on screen. After each epoch the checkpoint, then the log: the checkpoint
    holds every row, so a resume rewrites the log from it. An interrupt loses the epoch in progress."""
    s, progress = trainer.s, Progress(trainer)

    def after_cycle(cycle: int, loss_sums: dict) -> None:
        progress.cycle_done(cycle, loss_sums)
        bad = next((k for k, v in loss_sums.items() if not math.isfinite(float(v))), None)
        if bad:
            raise TrainingDiverged(f"training diverged: {bad} became {float(loss_sums[bad])} in epoch "
                                   f"{trainer.epoch + 1}, cycle {cycle} (try a smaller --lr or --reg)")

    def after_epoch(row: dict) -> bool:
        progress.epoch_done(row)
        if s.save or s.save_agent:
            state = trainer.state_dict()
            if s.save:
                write_atomically(s.save, "checkpoint", lambda f: torch.save(state, f), "wb")
            if s.save_agent:
                write_atomically(s.save_agent, "agent file", lambda f: torch.save(agent_file_of(state), f), "wb")
        if s.log:
            write_csv(s.log, trainer.log_rows)
        return progress.out_of_time()

    try:
        trainer.train(after_cycle, after_epoch)
    except (EOFError, ConnectionError):  # a pipe to an AsyncVectorEnv worker, or stdout's (main handles that)
        workers = {p.sentinel: p for p in getattr(trainer.envs, "processes", [])}
        ended = workers and multiprocessing.connection.wait(list(workers), timeout=1)  # its end may lag its pipe's
        if not ended:
            raise
        workers[ended[0]].join()
        raise RunFailed(f"env worker process {workers[ended[0]].pid} ended (exit code "
                        f"{workers[ended[0]].exitcode})") from None
    finally:
        if progress.bar is not None:
            progress.bar.close()


# ==================================================================================================
# Checkpoints and logs: provenance, atomic writes, and one check of what a checkpoint holds.
# ==================================================================================================
CHECKPOINT_FORMAT, CHECKPOINT_VERSION = "mhrl-checkpoint", 1
AGENT_FORMAT, AGENT_VERSION = "mhrl-agent", 1  # a checkpoint without what only training needs
VERSIONS = {CHECKPOINT_FORMAT: CHECKPOINT_VERSION, AGENT_FORMAT: AGENT_VERSION}


def describe(error: BaseException) -> str:
    """An exception as one short line."""
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0]}" if text else type(error).__name__


@functools.lru_cache(maxsize=None)
def code_provenance(path: str = __file__) -> dict:
    """Which code makes a run, for every log row and checkpoint: the sha256 (first 12 hex digits) of
    the mhrl.py that runs; the git commit when that file is committed there and unchanged since ('',
    e.g. for an edited file or a copy outside git); the torch version; whether the CPU has AMX-BF16."""
    folder, name = os.path.split(os.path.abspath(path))
    with open(path, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()[:12]

    def git(*args) -> Optional[str]:
        with contextlib.suppress(OSError, subprocess.SubprocessError):
            done = subprocess.run(["git", "-C", folder, *args], capture_output=True, text=True, timeout=10)
            return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    unchanged = commit and None not in (git("ls-files", "--error-unmatch", name), git("diff", "--quiet", "HEAD", name))
    return {"code_sha256": digest, "code_commit": commit if unchanged else "",
            "torch_version": str(torch.__version__), "cpu_amx": cpu_has_amx_bf16()}


def write_atomically(path: str, what: str, write: Callable, mode: str = "w") -> None:
    """write(f) into a temporary file, then rename it to path: a run killed or a disk full mid-write
    keeps the previous file whole and leaves no temporary file."""
    temporary = f"{path}.tmp{os.getpid()}"
    try:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(temporary, mode, **({"newline": ""} if mode == "w" else {})) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())  # on disk before the rename makes it the file
        os.replace(temporary, path)
    except BaseException as error:  # Ctrl-C in the middle, too
        with contextlib.suppress(OSError):
            os.remove(temporary)
        if isinstance(error, Exception):
            raise RunFailed(f"cannot write {what} '{path}' ({describe(error)})") from error
        raise


def write_csv(path: str, rows: list[dict]) -> None:
    """The whole log at once, so that a column added since an old checkpoint gets its header entry."""
    def write(f):
        if rows:
            writer = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for row in rows for k in row)))
            writer.writeheader()
            writer.writerows(rows)
    write_atomically(path, "log", write)


def mismatch(saved, expected, where: str = "") -> Optional[str]:
    """Where a state read from a file differs in kind from `expected`, a state of the same parts: a
    part missing, a tensor of another shape or dtype (the replay buffer's may hold any number of
    episodes), a value of another type. None if nowhere."""
    if isinstance(expected, dict):
        if not isinstance(saved, dict):
            return f"{where} is not a dictionary"
        for key, value in expected.items():
            inner = f"{where}.{key}" if where else str(key)
            found = f"{inner} is missing" if key not in saved else mismatch(saved[key], value, inner)
            if found:
                return found
    elif isinstance(expected, torch.Tensor):
        episodes = where.startswith("training.buffer.data.")  # (episodes, T or T + 1, size)
        if not isinstance(saved, torch.Tensor) or (saved.dtype, saved.shape[episodes:]) != (
                expected.dtype, expected.shape[episodes:]):
            found = f"{tuple(saved.shape)} {saved.dtype}" if isinstance(saved, torch.Tensor) else type(saved).__name__
            wanted = ", ".join(map(str, ("any",) * episodes + tuple(expected.shape[episodes:])))
            return f"{where} is {found}, expected ({wanted}) {expected.dtype}"
    elif isinstance(expected, (bool, str, list)):
        if type(saved) is not type(expected):
            return f"{where} is {saved!r}, not a {type(expected).__name__}"
    elif isinstance(expected, (int, float)) and (isinstance(saved, bool) or not isinstance(saved, (int, float))):
        return f"{where} is {saved!r}, not a number"
    return None


def settings_from_checkpoint(state: dict) -> Settings:
    """The settings a checkpoint was saved with, checked as the command line's are. Names this
    mhrl.py does not know are ignored; settings an older checkpoint lacks take their defaults."""
    defaults = dataclasses.asdict(Settings())
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in state["settings"].items() if k in defaults}
    problem = mismatch(values, {k: v for k, v in defaults.items() if k in values and v is not None})
    if problem:
        raise UsageError("--" + problem.replace("_", "-"))
    settings = Settings(**values)
    check_settings(settings)
    return settings


def load_checkpoint(path: str) -> dict:
    """A checkpoint or an agent file, its format, version and settings checked (its tensors: by `restore`)."""
    if not os.path.isfile(path):
        raise UsageError(f"checkpoint '{path}' does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001
        raise UsageError(f"cannot read checkpoint '{path}' ({type(error).__name__}); "
                         "is it a file --save or --save-agent wrote?")
    if not isinstance(state, dict) or state.get("format") not in VERSIONS:
        raise UsageError(f"'{path}' is not an mhrl checkpoint or agent file")
    kind = "checkpoint" if state["format"] == CHECKPOINT_FORMAT else "agent file"
    if state.get("version") != VERSIONS[state["format"]]:
        raise UsageError(f"'{path}' is an mhrl {kind} of version {state.get('version')}; "
                         f"this mhrl.py reads version {VERSIONS[state['format']]}")
    problem = mismatch(state, {"settings": {}, "agent": {}, "training": {}})
    if problem:
        raise UsageError(f"checkpoint '{path}' is damaged: {problem}")
    try:
        settings_from_checkpoint(state)
    except UsageError as error:
        raise UsageError(f"checkpoint '{path}' holds invalid settings: {error}") from None
    return state


def restore(trainer: Trainer, state: dict, path: str, training: bool = True) -> None:
    """Load a checkpoint (or, training=False, an agent file) into a trainer built from its settings:
    networks and normalisers, and for a resume optimisers, buffer, counters, log rows and random states too."""
    expected = {"agent": trainer.agent.state_dict(with_training_state=training),
                "training": trainer.state_dict()["training"] if training else {"epoch": 0}}
    problem = mismatch(state, expected)
    if problem is None and training and not all(isinstance(row, dict) for row in state["training"]["log_rows"]):
        problem = "training.log_rows is not a list of rows"
    if problem:
        raise UsageError(f"checkpoint '{path}' does not fit its own settings: {problem}")
    try:
        trainer.load_state_dict(state) if training else trainer.agent.load_state_dict(state["agent"])
    except Exception as error:  # noqa: BLE001 - whatever a damaged file makes torch or numpy raise
        raise UsageError(f"checkpoint '{path}' cannot be loaded: {describe(error)}") from None


def load_trained(path: str, state: Optional[dict] = None, **changes) -> Trainer:
    """The trained agent of a checkpoint (state: the checkpoint if already read), in a Trainer of the
    checkpoint's settings with `changes` (e.g. eval_episodes=100), at the checkpoint's epoch. The
    caller opens the envs it needs (open_envs) and closes the trainer."""
    state = load_checkpoint(path) if state is None else state
    settings = dataclasses.replace(settings_from_checkpoint(state), **changes)
    check_settings(settings)
    trainer = Trainer(settings)
    try:
        restore(trainer, state, path, training=False)
    except BaseException:
        trainer.close()
        raise
    trainer.epoch = state["training"]["epoch"]
    return trainer


# ==================================================================================================
# A run's files are its own: what a fresh run or a resume may take, and a lock while it runs.
# ==================================================================================================
def same_file(a: str, b: str) -> bool:
    with contextlib.suppress(OSError):
        return bool(a and b) and os.path.samefile(a, b)
    return False


def log_holds_rows_of(path: str, rows: list[dict]) -> bool:
    """Whether the CSV at path is absent or empty, or holds the first rows of `rows`, as the log of
    the run whose checkpoint holds them does (a row is logged just after its checkpoint is written)."""
    if not os.path.exists(path) or os.path.getsize(path) == 0:
        return True
    try:
        with open(path, newline="") as f:
            logged = list(csv.DictReader(f))
    except (OSError, UnicodeDecodeError, csv.Error):
        return False
    expected = [{k: "" if v is None else str(v) for k, v in row.items()} for row in rows]  # as csv writes them
    return len(logged) <= len(expected) and logged == expected[:len(logged)]


def hold_lock(path: str, flag: str, held: contextlib.ExitStack) -> None:
    """Lock PATH.lock until `held` closes, so that no two runs write one file: flock on POSIX, a byte
    lock on Windows, dropped by the OS when the process ends however it ends. Creating it also proves
    the folder writable. Where the file system has no locks, the run goes on unlocked."""
    lock_path = path + ".lock"
    while True:
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as error:
            raise UsageError(f"{flag} '{path}' cannot be written: {error.strerror} ({lock_path})") from None
        try:
            try:
                import fcntl
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except ImportError:
                import msvcrt  # Windows; neither module: an ImportError, and no lock
                msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
        except (BlockingIOError, PermissionError):
            holder = b""
            with contextlib.suppress(OSError):
                holder = os.read(fd, 32)
            os.close(fd)
            raise UsageError(f"{flag} '{path}' is in use by another mhrl run (pid {holder.decode().strip() or '?'}); "
                             "wait for it to end, or choose another file") from None
        except (OSError, ImportError):  # no locks here: nothing to hold
            os.close(fd)
            with contextlib.suppress(OSError):
                os.remove(lock_path)
            return
        with contextlib.suppress(OSError):
            if os.stat(lock_path).st_ino == os.fstat(fd).st_ino:
                break
        os.close(fd)  # its last holder removed the file between our open and our lock: lock the new one
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())

    def release():
        with contextlib.suppress(OSError):
            os.remove(lock_path)  # while still locked: a run that opened it meanwhile retries (above)
        os.close(fd)
    held.callback(release)


def claim_run_files(s: Settings, state: Optional[dict], held: contextlib.ExitStack) -> Settings:
    """Check and lock --save and --log before anything is built. Each must be a writable file and
    not another run's: a fresh run takes only files that are absent or empty; a resume also takes
    the checkpoint it resumes and a log that holds its rows. --overwrite lifts the second rule, never
    the lock. Returns the settings with both paths made absolute, as the checkpoint records them."""
    paths = {}
    for flag, path in (("--save", s.save), ("--log", s.log), ("--save-agent", s.save_agent)):
        if path:
            path, folder = os.path.abspath(path), os.path.dirname(os.path.abspath(path))
            if os.path.isdir(path):
                raise UsageError(f"{flag} '{path}' is a folder; give a file name")
            if path in paths.values():
                raise UsageError(f"{' and '.join(f for f, p in paths.items() if p == path)} and {flag} are the same "
                                 f"file '{path}'")
            try:
                os.makedirs(folder, exist_ok=True)
            except OSError as error:
                why = "it is a file" if isinstance(error, FileExistsError) else error.strerror
                raise UsageError(f"{flag} '{path}': cannot create its folder '{folder}' ({why})") from None
            hold_lock(path, flag, held)
            paths[flag] = path
    save, log, save_agent = paths.get("--save", ""), paths.get("--log", ""), paths.get("--save-agent", "")
    if not s.overwrite and save and os.path.exists(save) and os.path.getsize(save) \
            and not (state and same_file(save, s.resume)):
        raise UsageError(f"--save '{save}' already exists (another run's checkpoint?); choose another file, "
                         "resume it with --resume, or give --overwrite to replace it")
    if not s.overwrite and save_agent and os.path.exists(save_agent) and os.path.getsize(save_agent) \
            and not (state and same_file(save_agent, state["settings"].get("save_agent", ""))):
        raise UsageError(f"--save-agent '{save_agent}' already exists (another run's agent?); choose another file, "
                         "or give --overwrite to replace it")
    if not s.overwrite and log and not log_holds_rows_of(log, state["training"]["log_rows"] if state else []):
        raise UsageError(f"--log '{log}' already holds rows of another run; choose another file, "
                         "or give --overwrite to replace it")
    return dataclasses.replace(s, save=save, log=log, save_agent=save_agent)


# What a resume may change. The invocation's own settings come from the command line (their defaults
# if not given), never from the checkpoint; the others keep the run's unless given.
INVOCATION_SETTINGS = {"threads", "vector", "overwrite", "minutes"}
RESUME_MAY_CHANGE = INVOCATION_SETTINGS | {"epochs", "log", "save", "save_agent", "resume", "precision"}


def resumed_settings(asked: Settings, given: set[str], state: dict) -> Settings:
    """The settings of the run a checkpoint holds, with what this resume changes. It saves to the
    checkpoint it resumes unless given --save. It continues the run's log only if that checkpoint is
    the one its run saves to: a copy's run may have gone on, so a copy needs --log (or --overwrite)."""
    saved = settings_from_checkpoint(state)
    clash = sorted(n for n in given - RESUME_MAY_CHANGE if getattr(asked, n) != getattr(saved, n))
    if clash:
        may = ", ".join("--" + n.replace("_", "-") for n in sorted(RESUME_MAY_CHANGE - {"resume"}))
        raise UsageError(f"--{clash[0].replace('_', '-')} differs from the run being resumed; "
                         f"a resumed run keeps its settings (only {may} may change)")
    if not ("log" in given or not saved.log or same_file(asked.resume, saved.save) or asked.overwrite):
        raise UsageError(f"'{asked.resume}' is not the checkpoint its run saves to ('{saved.save}'), so the "
                         f"run's log '{saved.log}' may have gone on without it: give this resume a --log of its "
                         "own, or --overwrite to rewrite that one from the checkpoint")
    return dataclasses.replace(saved, resume=asked.resume, save=asked.save if "save" in given else asked.resume,
                               **{n: getattr(asked if n in given else saved, n)
                                  for n in ("log", "epochs", "precision", "save_agent")},
                               **{n: getattr(asked, n) for n in INVOCATION_SETTINGS})


# ==================================================================================================
# Presets: schedules, never the method's maths. 'paper' is the authors' schedule, the flags' own
# defaults; 'laptop' is the schedule chosen by success per wall-clock minute on two CPU cores, for
# the env family a study found one for (results/README.md). A preset sets only the flags of
# PRESET_SETTINGS, and only those not on the command line.
# ==================================================================================================
PRESET_SETTINGS = {"cycles", "episodes", "updates", "batch_size", "eval_episodes", "vector"}
PRESETS: dict[str, dict[str, dict]] = {
    "paper": {},
    "laptop": {"PointMaze": {"cycles": 10, "episodes": 2, "updates": 40, "batch_size": 256, "eval_episodes": 20,
                             "vector": "sync"}},  # Fetch has none: none of the study's left chance in 30 min
}


def apply_preset(s: Settings, given: set[str]) -> Settings:
    """The settings with the preset's schedule for the env's family, except for the flags given."""
    family = next((f for f in ("Fetch", "PointMaze", "HandManipulate") if s.env.startswith(f)), s.env)
    if s.preset != "paper" and family not in PRESETS[s.preset]:
        raise UsageError(f"--preset {s.preset} has schedules for {', '.join(PRESETS[s.preset])}, not for "
                         f"'{s.env}': use --preset paper, or give the schedule flags (results/README.md says why)")
    return dataclasses.replace(s, **{k: v for k, v in PRESETS[s.preset].get(family, {}).items() if k not in given})


# ==================================================================================================
# The command line: settings checked, parsed, and main.
# ==================================================================================================
RULES = [("at least 1", lambda v: v >= 1, ["epochs", "cycles", "episodes", "batch_size", "buffer_size", "hidden",
          "metric_dim", "asym_heads", "small_hidden", "capable_hidden", "capable_layers", "hops", "replan_every"]),
         ("0 or more", lambda v: v >= 0, ["updates", "eval_episodes", "flat_acting_every", "plan_delay", "threads",
                                          "minutes", "reg", "action_noise", "action_penalty"]),
         ("in [0, 1]", lambda v: 0 <= v <= 1, ["rho", "relabel_prob", "random_action_prob"]),
         ("> 0", lambda v: v > 0, ["lr", "clip_obs", "clip_normalised", "std_floor"]),
         ("in (0, 1)", lambda v: 0 < v < 1, ["gamma"]),
         ("at most 16 (the paper uses 1-4)", lambda v: v <= 16, ["hops"])]


def check_settings(s: Settings) -> None:
    """Settings from the command line, a checkpoint or code; each problem a UsageError of one line."""
    for f in dataclasses.fields(s):
        value, flag = getattr(s, f.name), "--" + f.name.replace("_", "-")
        if f.metadata["choices"] and value not in f.metadata["choices"]:
            raise UsageError(f"{flag} must be one of {', '.join(f.metadata['choices'])}, got {value!r}")
        if isinstance(value, float) and not math.isfinite(value):  # nan passes every test below
            raise UsageError(f"{flag} must be a finite number, got {value}")
        for must, holds, names in RULES:
            if f.name in names and value is not None and not holds(value):
                raise UsageError(f"{flag} must be {must}, got {value}")
    if s.agent == "flat" and (s.reg or s.replan_every != 1 or s.plan_delay):
        raise UsageError("--reg > 0, --replan-every and --plan-delay need --agent hier: the flat baseline has no "
                         "regulariser and no planner")


def parse_args(argv: Optional[list[str]] = None) -> tuple[Settings, set[str]]:
    """Settings from the command line, and the names of the flags on it, whatever their values (a
    resume keeps its run's settings except those given, even when given at their default)."""
    import argparse
    parser = argparse.ArgumentParser(prog="mhrl.py", description=__doc__.split("\n\n")[0].replace("\n", " "),
                                     formatter_class=lambda prog: argparse.HelpFormatter(prog, max_help_position=38,
                                                                                         width=200))
    for f in dataclasses.fields(Settings):
        default = "" if f.default in ("", None, ()) or f.default is False else f" [{f.default}]"
        kind = {"bool": {"action": "store_true"}, "tuple": {"nargs": 2, "metavar": ("CKPT", "OUT")}}.get(
            f.type, {"type": {"int": int, "str": str}.get(f.type, float), "choices": f.metadata["choices"]})
        # SUPPRESS: a flag not on the command line leaves no attribute, so the namespace is what was given.
        parser.add_argument("--" + f.name.replace("_", "-"), dest=f.name, default=argparse.SUPPRESS,
                            help=f.metadata["help"] + default, **kind)

    def error(message: str):
        raise UsageError(message)

    parser.error = error  # one line, not argparse's usage dump
    given = {k: tuple(v) if isinstance(v, list) else v for k, v in vars(parser.parse_args(argv)).items()}
    return Settings(**given), set(given)


class Terminated(KeyboardInterrupt):
    """SIGTERM, as batch systems and Ray stop a job: handled as Ctrl-C is, exit code 143."""


def terminate(signum, frame):
    raise Terminated()


def main(argv: Optional[list[str]] = None) -> int:
    with contextlib.suppress(ValueError):  # only the main thread may set it; elsewhere SIGTERM keeps its default
        previous_sigterm = signal.signal(signal.SIGTERM, terminate)
    try:
        with contextlib.ExitStack() as held:  # the locks on the run's files, released however main ends
            settings, given = parse_args(argv)
            settings = apply_preset(settings, given)
            check_settings(settings)
            torch.set_num_threads(update_threads(settings))
            if settings.export_agent:
                return export_agent(*settings.export_agent)
            if settings.eval:
                return evaluate_checkpoint(settings, given)
            state = load_checkpoint(settings.resume) if settings.resume else None
            if state is not None and state["format"] == AGENT_FORMAT:
                raise UsageError(f"'{settings.resume}' is an agent file, without the replay buffer and optimisers "
                                 "that a resume needs: resume its run's checkpoint")
            if state is not None:
                settings = resumed_settings(settings, given, state)
            settings = claim_run_files(settings, state, held)
            if settings.precision == "bf16" and not cpu_has_bf16_products():
                print("mhrl.py: warning: bf16 products on a CPU without AMX-BF16 or AVX512-BF16 run about 50x slower "
                      "than fp32" + (" (the resumed run used bf16: give --precision fp32 to switch)" if state else ""),
                      file=sys.stderr)
            trainer = Trainer(settings)
            try:
                if state is not None:
                    restore(trainer, state, settings.resume)
                    if trainer.epoch >= settings.epochs:
                        print(f"mhrl.py: '{settings.resume}' has trained {trainer.epoch} of its {settings.epochs} "
                              "epochs: nothing to do (give --epochs N to train on)", file=sys.stderr)
                        return 0
                if settings.log:  # a new log, or the resumed run's rows as of its checkpoint
                    write_csv(settings.log, trainer.log_rows)
                run(trainer)
            finally:
                trainer.close()
            return 0
    except UsageError as error:
        print(f"mhrl.py: error: {error}", file=sys.stderr)
        return 2
    except (TrainingDiverged, RunFailed) as error:
        print(f"mhrl.py: {'' if isinstance(error, TrainingDiverged) else 'error: '}{error}; the last checkpoint and "
              "log rows are intact", file=sys.stderr)
        return 1
    except KeyboardInterrupt as stop:
        name, code = ("SIGTERM", 143) if isinstance(stop, Terminated) else ("SIGINT", 130)
        print(f"mhrl.py: interrupted ({name}); the last checkpoint and log rows are intact", file=sys.stderr)
        return code
    except BrokenPipeError:  # stdout's reader has gone (`| head`): stop quietly, as Unix tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit's flush
        return 141
    finally:
        if "previous_sigterm" in locals():
            signal.signal(signal.SIGTERM, previous_sigterm)


EVAL_TAKES = {"eval", "eval_episodes", "seed", "episodes", "vector", "threads", "precision", "replan_every",
              "plan_delay"}


def evaluate_checkpoint(settings: Settings, given: set[str]) -> int:
    """--eval: the agent of a checkpoint or agent file, as saved, on deterministic episodes of --seed."""
    state = load_checkpoint(settings.eval)
    saved = settings_from_checkpoint(state)
    conflicting = sorted(n for n in given - EVAL_TAKES if getattr(settings, n) != getattr(saved, n))
    if conflicting:  # a flag that would change the agent is refused rather than ignored
        name, takes = conflicting[0], ", ".join("--" + n.replace("_", "-") for n in sorted(EVAL_TAKES - {"eval"}))
        raise UsageError(f"--{name.replace('_', '-')} {getattr(settings, name)} differs from the checkpoint's "
                         f"{getattr(saved, name)}: --eval evaluates the checkpoint as saved (it takes {takes})")
    trainer = load_trained(settings.eval, state, eval_episodes=settings.eval_episodes, seed=settings.seed,
                           **{n: getattr(settings, n) for n in EVAL_TAKES - {"eval", "eval_episodes", "seed"}
                              if n in given})
    s = trainer.s
    try:
        trainer.open_envs()
        success = evaluate(trainer.agent, trainer.eval_envs, trainer.info, s.eval_episodes,
                           np.random.default_rng([settings.seed, 2]))
    finally:
        trainer.close()
    every = "at every step" if s.replan_every == 1 else f"every {s.replan_every} steps"
    late = f", {s.plan_delay} step{'s' * (s.plan_delay != 1)} late" if s.plan_delay else ""
    planning = f", a plan {every}{late}" if (s.replan_every, s.plan_delay) != (1, 0) else ""  # Alg. 3: not said
    print(f"{s.env} {s.agent} agent, {s.worker} worker, epoch {trainer.epoch}: "
          f"success rate {success:.3f} over {s.eval_episodes} episodes{planning}, {s.precision} products")
    return 0


# ==================================================================================================
# Agent files: a trained agent without what only training needs, small enough to share and commit.
# ==================================================================================================
def agent_file_of(state: dict) -> dict:
    """The agent file of a checkpoint's state: the networks acting needs, the normalisers, the
    settings (without the run's file paths), the env facts, the provenance of the code that trained
    it and its log rows. No replay buffer, optimisers or target networks: ~2 MB."""
    paths = {"save": "", "log": "", "save_agent": "", "resume": "", "eval": ""}
    return {"format": AGENT_FORMAT, "version": AGENT_VERSION, "provenance": state["provenance"],
            "settings": state["settings"] | paths, "env_info": state["env_info"],
            "agent": {"networks": {n: state["agent"]["networks"][n] for n in Agent.ACTING_NETWORKS},
                      "normalisers": state["agent"]["normalisers"]},
            "training": {k: state["training"][k] for k in ("epoch", "env_steps", "updates", "log_rows")}}


def export_agent(checkpoint: str, out: str) -> int:
    """--export-agent CKPT OUT: the agent file of a checkpoint, checked to load as the checkpoint does."""
    state = load_checkpoint(checkpoint)
    load_trained(checkpoint, state).close()  # the checkpoint fits its settings
    write_atomically(out, "agent file", lambda f: torch.save(agent_file_of(state), f), "wb")
    print(f"{out}: the {state['settings']['agent']} agent of {checkpoint} at epoch {state['training']['epoch']}, "
          f"{os.path.getsize(out) / 1e6:.1f} MB")
    return 0

if __name__ == "__main__":
    sys.exit(main())
