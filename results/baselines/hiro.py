"""HIRO (Nachum et al., 2018, "Data-Efficient Hierarchical Reinforcement Learning") and HIRO + Freeze
(the paper's App. D): the tightly coupled hierarchy that the paper's Figs. 10-12 compare with.
Written from the HIRO paper, not from any code.

    python results/baselines/hiro.py --env FetchPush-v4 --worker capable --reward sparse --epochs 12 --log hiro.csv
    python results/baselines/hiro.py --env PointMaze_Medium_Diverse_GR-v3 --worker small --reward dense --freeze 0.2
    python results/baselines/hiro.py --env FetchPush-v4 --epochs 12 --log hiro.csv --save hiro.pt   # a checkpoint each epoch
    python results/baselines/hiro.py --resume hiro.pt --epochs 20 --log hiro.csv                     # continue it exactly

The method, as the HIRO paper states it:
- Two TD3 agents. The high level sees the state and the task's goal, and every c = 10 steps proposes
  a subgoal g: a desired change of a slice of the state (SUBGOAL_SPACES). Between proposals the
  subgoal moves by the goal transition h(s, g, s') = s + g - s', so that s + g, the point aimed at,
  stays fixed.
- The low level sees the state and its subgoal; its reward is -||s + g - s'|| over the slice, zero
  exactly when the step lands on the point aimed at.
- The high level's transition holds the sum of the env's c rewards, from s_t to s_{t+c}. Before it
  trains, the subgoal is relabelled (the off-policy correction): of the original g_t, s_{t+c} - s_t
  and 8 samples around the latter (Gaussian, clipped to the subgoal range), the one kept maximises
  the low level's log-likelihood of the c stored actions, with the subgoal carried along by h. Under
  the low level's Gaussian exploration that is the smallest sum of ||a_i - mu_lo(s_i, g_i)||^2.
- HIRO + Freeze (--freeze F): the first fraction F of the env steps trains the low level alone, on
  subgoals drawn uniformly from the subgoal range (no high-level updates); then the low level's
  actor and critic are frozen and the high level trains on.

What the HIRO paper leaves to the task, and what is chosen here (also in results/README.md):
- The subgoal slice and range (SUBGOAL_SPACES): Fetch, the gripper and object positions, +-0.2 m
  per coordinate per 10 steps (10 steps of the largest action move the gripper about 0.3 m); PointMaze,
  the ball's (x, y), +-0.5 m (its velocity is capped at 5 m/s and a step is 0.01 s).
- Exploration: Gaussian, 0.1 of the range at both levels (HIRO: 1.0 in ranges of about 10 to 30).
- Off-policy correction samples: standard deviation 0.5 of the subgoal range.
- TD3 as Fujimoto et al.: twin critics, target policy noise 0.2 (clipped to 0.5) of the range,
  actor updates every 2 critic updates, Polyak 0.005, discount 0.99 at both levels, batch 100,
  Adam with learning rates 1e-4 (actors) and 1e-3 (critics), one low-level update per env step and
  one high-level update per c env steps, no input normalisation.
- Precision (--precision auto): the off-policy correction's products (10,000 rows through the low
  level's actor per high-level update) in bf16 where the CPU computes bf16 products in hardware, by
  mhrl.py's rule; fp32 elsewhere, and everywhere else. The correction only ranks the 10 candidates.
- Workers (--worker): capable, 2 x 300 hidden units, as the HIRO paper; small, 2 x 8, as the paper
  states for its resource-constrained HIRO runs. The high level always has 2 x 300.
- Rewards (--reward): sparse, the env's own (0 on success, -1 elsewhere, mhrl's convention); dense,
  the negative distance of the achieved goal to the task's goal.

Everything else is mhrl's, so that the curves sit beside its runs: the env facts, the episodes
(mhrl.run_episodes, which acts on a subgoal planned every c steps), the evaluation (mhrl.evaluate
on the evaluation seeds of mhrl's epochs, the same deterministic episodes and success), seeding,
the epoch of 50 cycles x 20 episodes, and a CSV log whose rows name the code (this file's sha256
and mhrl.py's).
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import os
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)
import mhrl  # noqa: E402

# env id prefix -> (the coordinates of the observation a subgoal lives in, and the subgoal range:
# the largest change per coordinate in c steps). Gymnasium-Robotics' AntMaze keeps the ant's (x, y)
# out of its observation (only in the achieved goal), so a subgoal there needs more than a slice.
SUBGOAL_SPACES = {"Fetch": (slice(0, 6), 0.2), "PointMaze": (slice(0, 2), 0.5)}
WORKERS = {"capable": [300, 300], "small": [8, 8]}


@dataclasses.dataclass
class HiroSettings:
    env: str = "FetchPush-v4"
    worker: str = "capable"
    reward: str = "sparse"
    freeze: float = 0.0          # HIRO + Freeze: the fraction of env steps that pre-trains the low level
    c: int = 10                  # steps per subgoal
    epochs: int = 12
    cycles: int = 50
    episodes: int = 20
    batch_size: int = 100
    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    explore_noise: float = 0.1   # of the range, both levels
    policy_noise: float = 0.2    # TD3's target smoothing, of the range
    noise_clip: float = 0.5
    policy_delay: int = 2
    candidates: int = 8          # off-policy correction: samples besides g_t and s_{t+c} - s_t
    candidate_std: float = 0.5   # of the subgoal range
    buffer_size: int = 1_000_000
    eval_episodes: int = 100
    seed: int = 0
    threads: int = 1
    precision: str = "auto"      # of the off-policy correction's products; auto: bf16 where the CPU has bf16 products
    log: str = ""                # a CSV row after every epoch
    save: str = ""               # a checkpoint after every epoch, before its row is logged: --resume continues it


# --- The goal transition, the low-level reward, the off-policy correction --------------------------
def goal_transition(s: np.ndarray, g: np.ndarray, s_next: np.ndarray) -> np.ndarray:
    """h(s, g, s') = s + g - s' (on the subgoal slice): s + g, the point aimed at, stays fixed."""
    return s + g - s_next


def low_level_reward(s: np.ndarray, g: np.ndarray, s_next: np.ndarray) -> np.ndarray:
    """-||s + g - s'||: zero exactly when the step lands on the point aimed at."""
    return -np.linalg.norm(s + g - s_next, axis=-1)


def correct_subgoals(actor: nn.Module, observations: torch.Tensor, slices: torch.Tensor, actions: torch.Tensor,
                     subgoals: torch.Tensor, rng: np.random.Generator, candidates: int, std: float,
                     low: np.ndarray, high: np.ndarray,
                     precision: str = "fp32") -> tuple[torch.Tensor, torch.Tensor]:
    """The off-policy correction of a batch of high-level transitions. observations (B, c, S) and
    slices (B, c + 1, k) are s_t .. s_{t+c-1} and the slices of s_t .. s_{t+c}; actions (B, c, A) the
    low level's stored actions; subgoals (B, k) the proposed g_t. Returns the kept subgoal (B, k),
    the candidate that maximises log mu_lo(a_t..a_{t+c-1} | s, g~) with g~ carried along by h, and
    the index kept (0: the original, 1: s_{t+c} - s_t, then the samples). precision "bf16": the
    actor's products in bf16, ~3x faster for these B x c x (2 + n) rows where the CPU has bf16 products."""
    B, c, k = slices.shape[0], slices.shape[1] - 1, slices.shape[2]
    delta = (slices[:, -1] - slices[:, 0]).numpy()
    samples = delta[:, None] + std * rng.standard_normal((B, candidates, k))
    options = np.concatenate([subgoals.numpy()[:, None], delta[:, None], samples], 1)  # (B, 2 + n, k)
    options = torch.from_numpy(np.clip(options, low, high).astype(np.float32))
    n = options.shape[1]
    # g~ at step i: g~_0 + s_0 - s_i (h applied i times), for every candidate at once.
    carried = options[:, None] + (slices[:, None, :1] - slices[:, :c, None])  # (B, c, n, k)
    with torch.no_grad(), torch.autocast("cpu", torch.bfloat16, enabled=precision == "bf16"):
        predicted = actor(observations[:, :, None].expand(B, c, n, -1), carried).float()  # (B, c, n, A)
    score = -((actions[:, :, None] - predicted) ** 2).sum(-1).sum(1)  # (B, n): log-likelihood up to scale
    kept = score.argmax(1)
    return options[torch.arange(B), kept], kept


# --- TD3 ------------------------------------------------------------------------------------------
def mlp(sizes: list[int], out_tanh: bool = False) -> nn.Sequential:
    layers = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(n_in, n_out))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers, *([nn.Tanh()] if out_tanh else []))


class Actor(nn.Module):
    """mu(s, goal) in [-scale, scale]."""

    def __init__(self, state_dim: int, goal_dim: int, action_dim: int, hidden: list[int], scale):
        super().__init__()
        self.net = mlp([state_dim + goal_dim, *hidden, action_dim], out_tanh=True)
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32).expand(action_dim).clone())

    def forward(self, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([state, goal], -1)) * self.scale


class TwinCritic(nn.Module):
    def __init__(self, state_dim: int, goal_dim: int, action_dim: int, hidden: list[int]):
        super().__init__()
        self.q1, self.q2 = (mlp([state_dim + goal_dim + action_dim, *hidden, 1]) for _ in range(2))

    def forward(self, state, goal, action) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([state, goal, action], -1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


class TD3:
    """One level: actor and twin critic with targets, goal-conditioned."""

    def __init__(self, state_dim: int, goal_dim: int, action_dim: int, hidden: list[int], scale, h: HiroSettings):
        self.h, self.scale = h, torch.as_tensor(scale, dtype=torch.float32)
        self.actor = Actor(state_dim, goal_dim, action_dim, hidden, scale)
        self.critic = TwinCritic(state_dim, goal_dim, action_dim, hidden)
        self.actor_target, self.critic_target = copy.deepcopy(self.actor), copy.deepcopy(self.critic)
        self.actor_optimiser = torch.optim.Adam(self.actor.parameters(), lr=h.actor_lr, fused=True)
        self.critic_optimiser = torch.optim.Adam(self.critic.parameters(), lr=h.critic_lr, fused=True)
        self.updates, self.frozen = 0, False

    def update(self, state, goal, action, reward, next_state, next_goal) -> dict:
        h = self.h
        with torch.no_grad():
            noise = (torch.randn_like(action) * h.policy_noise).clamp(-h.noise_clip, h.noise_clip) * self.scale
            next_action = torch.max(torch.min(self.actor_target(next_state, next_goal) + noise, self.scale), -self.scale)
            target = reward + h.gamma * torch.min(*self.critic_target(next_state, next_goal, next_action))
        q1, q2 = self.critic(state, goal, action)
        critic_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.critic_optimiser.zero_grad()
        critic_loss.backward()
        self.critic_optimiser.step()
        losses = {"critic": critic_loss.item()}
        self.updates += 1
        if self.updates % h.policy_delay == 0:
            actor_loss = -self.critic(state, goal, self.actor(state, goal))[0].mean()
            self.actor_optimiser.zero_grad()
            actor_loss.backward()
            self.actor_optimiser.step()
            losses["actor"] = actor_loss.item()
            with torch.no_grad():
                for net, target_net in [(self.actor, self.actor_target), (self.critic, self.critic_target)]:
                    for p, q in zip(net.parameters(), target_net.parameters()):
                        q.lerp_(p, h.tau)
        return losses


# --- Acting: the two levels as mhrl.run_episodes drives a hierarchy -------------------------------
def as_input(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, np.float32))


class HiroActor:
    """What mhrl.run_episodes and mhrl.evaluate call: plan every c steps (hierarchical, replan_every
    = c), act on the plan held. A plan is the point aimed at, slice(s_t) + g_t in the env's units:
    h keeps it fixed, so acting on it with g = point - slice(s) is HIRO's subgoal carried along by h.
    With explore (a numpy Generator) both levels add Gaussian noise; plans are recorded."""

    hierarchical = True

    def __init__(self, high: TD3, low: TD3, coordinates: slice, low_bound: np.ndarray, high_bound: np.ndarray,
                 c: int, noise: float):
        self.high, self.low, self.coordinates = high, low, coordinates
        self.low_bound, self.high_bound, self.noise = low_bound, high_bound, noise
        self.s = argparse.Namespace(replan_every=c, plan_delay=0)
        self.explore, self.random_subgoals, self.plans = None, False, []

    def slice_of(self, raw_state: np.ndarray) -> np.ndarray:
        return np.asarray(raw_state, np.float32)[..., self.coordinates]

    @torch.no_grad()
    def plan(self, raw_state: np.ndarray, raw_goal: np.ndarray) -> torch.Tensor:
        n = raw_state.shape[0]
        if self.random_subgoals:  # HIRO + Freeze's pre-training: subgoals from the whole range
            g = self.explore.uniform(self.low_bound, self.high_bound, (n, self.low_bound.size))
        else:
            g = self.high.actor(as_input(raw_state), as_input(raw_goal)).numpy()
            if self.explore is not None:
                g = g + self.noise * self.high_bound * self.explore.standard_normal(g.shape)
        g = np.clip(g, self.low_bound, self.high_bound).astype(np.float32)
        self.plans.append(g)
        return torch.from_numpy(self.slice_of(raw_state) + g)

    @torch.no_grad()
    def act(self, raw_state, raw_goal, rng=None, subgoal=None) -> np.ndarray:
        g = subgoal.numpy() - self.slice_of(raw_state)
        action = self.low.actor(as_input(raw_state), as_input(g)).numpy()
        if rng is not None:
            action = np.clip(action + self.noise * rng.standard_normal(action.shape), -1.0, 1.0)
        return action.astype(np.float32)


# --- Training -------------------------------------------------------------------------------------
class Ring:
    """A replay buffer of rows (float32 arrays by name), the oldest replaced when full."""

    def __init__(self, capacity: int):
        self.capacity, self.size, self.next, self.arrays = capacity, 0, 0, {}

    def add(self, rows: dict[str, np.ndarray]) -> None:
        n = len(next(iter(rows.values())))
        index = (self.next + np.arange(n)) % self.capacity
        for key, value in rows.items():
            if key not in self.arrays:
                self.arrays[key] = np.zeros((self.capacity, *value.shape[1:]), np.float32)
            self.arrays[key][index] = value
        self.next, self.size = (self.next + n) % self.capacity, min(self.size + n, self.capacity)

    def state_dict(self) -> dict:
        return {"size": self.size, "next": self.next,
                "arrays": {k: torch.from_numpy(v[:self.size].copy()) for k, v in self.arrays.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.size, self.next, self.arrays = state["size"], state["next"], {}
        for key, value in state["arrays"].items():
            self.arrays[key] = np.zeros((self.capacity, *value.shape[1:]), np.float32)
            self.arrays[key][:self.size] = value.numpy()


class Hiro:
    def __init__(self, h: HiroSettings):
        self.h = h
        torch.manual_seed(h.seed)
        self.rng = np.random.default_rng(h.seed)
        env, self.info = mhrl.probe_env(h.env)
        compute_reward, shift = env.unwrapped.compute_reward, self.info.reward_shift
        self.env_reward = lambda achieved, goal: np.asarray(compute_reward(achieved, goal, None), np.float64) + shift
        env.close()
        family = next((f for f in SUBGOAL_SPACES if h.env.startswith(f)), None)
        if family is None:
            raise mhrl.UsageError(f"no subgoal space for '{h.env}' (one of {', '.join(SUBGOAL_SPACES)})")
        self.coordinates, bound = SUBGOAL_SPACES[family]
        info = self.info
        k = len(range(info.state_dim)[self.coordinates])
        self.high_bound = np.broadcast_to(np.asarray(bound, np.float32), (k,)).copy()
        self.low_bound = -self.high_bound
        self.high = TD3(info.state_dim, info.goal_dim, k, [300, 300], self.high_bound, h)
        self.low = TD3(info.state_dim, k, info.action_dim, WORKERS[h.worker], 1.0, h)
        self.actor = HiroActor(self.high, self.low, self.coordinates, self.low_bound, self.high_bound, h.c,
                               h.explore_noise)
        gym = mhrl.import_gymnasium()
        off = gym.vector.AutoresetMode.DISABLED
        self.envs = gym.vector.SyncVectorEnv([lambda: gym.make(h.env)] * h.episodes, autoreset_mode=off)
        self.eval_envs = gym.vector.SyncVectorEnv([lambda: gym.make(h.env)] * min(h.eval_episodes, 100),
                                                  autoreset_mode=off)
        self.low_data, self.high_data = Ring(h.buffer_size), Ring(h.buffer_size // h.c)
        self.precision = mhrl.resolve_precision(h.precision, h.batch_size * h.c * (2 + h.candidates))
        self.epoch = self.env_steps = 0
        self.rows: list[dict] = []  # the log, one row per epoch; kept in the checkpoint
        self.provenance = {"code_sha256": mhrl.code_provenance(os.path.abspath(__file__))["code_sha256"],
                           "mhrl_sha256": mhrl.code_provenance()["code_sha256"], "torch_version": str(torch.__version__)}

    def store(self, episodes: dict) -> None:
        """Low-level transitions of every step, and high-level segments of c steps, of a batch of
        episodes; the plans are the ones the actor recorded (one per c steps, in order)."""
        h, info, c = self.h, self.info, self.h.c
        states, achieved, goals, actions = (episodes[k] for k in ("state", "achieved_goal", "goal", "action"))
        n, T = actions.shape[:2]
        slices = states[..., self.coordinates]  # (n, T + 1, k)
        plans = np.stack(self.actor.plans, 1)  # (n, T / c, k): g at the steps 0, c, 2c, ...
        self.actor.plans = []
        aimed = np.repeat(slices[:, ::c][:, :plans.shape[1]] + plans, c, axis=1)[:, :T]  # the point held at each step
        g, g_next = aimed - slices[:, :T], aimed - slices[:, 1:]  # g_{t+1} = h(s_t, g_t, s_{t+1})
        low = {"state": states[:, :T], "goal": g, "action": actions, "next_state": states[:, 1:], "next_goal": g_next,
               "reward": low_level_reward(slices[:, :T], g, slices[:, 1:])}
        if h.reward == "sparse":
            rewards = self.env_reward(achieved[:, 1:], goals)
        else:
            rewards = -np.linalg.norm(achieved[:, 1:] - goals, axis=-1)
        starts = list(range(0, T - c + 1, c))
        high = {"state": states[:, starts], "goal": goals[:, starts], "subgoal": plans[:, :len(starts)],
                "reward": np.stack([rewards[:, t:t + c].sum(1) for t in starts], 1),
                "next_state": states[:, [t + c for t in starts]], "next_goal": goals[:, starts],
                "observations": np.stack([states[:, t:t + c] for t in starts], 1),
                "slices": np.stack([slices[:, t:t + c + 1] for t in starts], 1),
                "actions": np.stack([actions[:, t:t + c] for t in starts], 1)}
        self.low_data.add({k: v.reshape(-1, *v.shape[2:]) for k, v in low.items()})
        self.high_data.add({k: v.reshape(-1, *v.shape[2:]) for k, v in high.items()})

    def sample(self, data: "Ring", keys: list[str]) -> list[torch.Tensor]:
        index = self.rng.integers(0, data.size, self.h.batch_size)
        return [torch.from_numpy(data.arrays[k][index]) for k in keys]

    def update_high(self) -> dict:
        observations, slices, actions, subgoal, state, goal, reward, next_state, next_goal = self.sample(
            self.high_data, ["observations", "slices", "actions", "subgoal", "state", "goal", "reward", "next_state",
                             "next_goal"])
        corrected, kept = correct_subgoals(self.low.actor, observations, slices, actions, subgoal, self.rng,
                                           self.h.candidates, self.h.candidate_std * self.high_bound,
                                           self.low_bound, self.high_bound, self.precision)
        losses = self.high.update(state, goal, corrected, reward, next_state, next_goal)
        return {**losses, "kept_original": float((kept == 0).float().mean())}

    def train_epoch(self) -> dict:
        h, sums, counts = self.h, {}, {}
        started = time.perf_counter()
        for _ in range(h.cycles):
            pretraining = self.env_steps < h.freeze * h.epochs * h.cycles * h.episodes * self.info.horizon
            self.actor.explore, self.actor.random_subgoals = self.rng, pretraining
            episodes, _ = mhrl.run_episodes(self.actor, self.envs, self.info, self.rng, explore=True,
                                            replan_every=h.c)
            self.actor.explore, self.actor.random_subgoals = None, False
            self.store(episodes)
            steps = h.episodes * self.info.horizon
            self.env_steps += steps
            for step in range(steps):
                if not (h.freeze and not pretraining):  # HIRO + Freeze: the low level is fixed after pre-training
                    for key, value in self.low.update(*self.sample(self.low_data, ["state", "goal", "action", "reward",
                                                                                   "next_state", "next_goal"])).items():
                        sums[f"low_{key}"], counts[f"low_{key}"] = sums.get(f"low_{key}", 0) + value, counts.get(f"low_{key}", 0) + 1
                if not pretraining and step % h.c == 0:
                    for key, value in self.update_high().items():
                        sums[f"high_{key}"], counts[f"high_{key}"] = sums.get(f"high_{key}", 0) + value, counts.get(f"high_{key}", 0) + 1
        train_seconds = time.perf_counter() - started
        self.epoch += 1
        success = mhrl.evaluate(self.actor, self.eval_envs, self.info, h.eval_episodes,
                                np.random.default_rng([h.seed, self.epoch - 1, 1]))  # mhrl's evaluation seeds
        self.actor.plans = []
        row = {"epoch": self.epoch, "env_steps": self.env_steps, "success_rate": success,
               **{k: sums[k] / counts[k] for k in sorted(sums)}, "train_seconds": train_seconds,
               "epoch_seconds": time.perf_counter() - started, "pretraining": int(pretraining),
               "env": h.env, "agent": "hiro_freeze" if h.freeze else "hiro", "worker": h.worker, "reward": h.reward,
               "seed": h.seed, "precision": self.precision, **self.provenance}
        self.rows.append(row)
        return row

    LEVEL_PARTS = ("actor", "critic", "actor_target", "critic_target", "actor_optimiser", "critic_optimiser")

    def state_dict(self) -> dict:
        """Everything a resume needs to go on as if never stopped: read with weights_only=True."""
        levels = {name: {**{part: getattr(level, part).state_dict() for part in self.LEVEL_PARTS},
                         "updates": level.updates} for name, level in (("high", self.high), ("low", self.low))}
        return {"format": CHECKPOINT_FORMAT, "settings": dataclasses.asdict(self.h), "levels": levels,
                "replay": {"low": self.low_data.state_dict(), "high": self.high_data.state_dict()},
                "epoch": self.epoch, "env_steps": self.env_steps, "rows": self.rows,
                "numpy_rng": self.rng.bit_generator.state, "torch_rng": torch.get_rng_state()}

    def load_state_dict(self, state: dict) -> None:
        for name, level in (("high", self.high), ("low", self.low)):
            for part in self.LEVEL_PARTS:
                getattr(level, part).load_state_dict(state["levels"][name][part])
            level.updates = state["levels"][name]["updates"]
        self.low_data.load_state_dict(state["replay"]["low"])
        self.high_data.load_state_dict(state["replay"]["high"])
        self.epoch, self.env_steps, self.rows = state["epoch"], state["env_steps"], list(state["rows"])
        self.rng.bit_generator.state = state["numpy_rng"]
        torch.set_rng_state(state["torch_rng"])

    def save(self, path: str) -> None:
        mhrl.write_atomically(path, "checkpoint", lambda f: torch.save(self.state_dict(), f), mode="wb")

    def close(self) -> None:
        mhrl.close_envs(self.envs, self.eval_envs)


CHECKPOINT_FORMAT = "hiro-checkpoint"
RESUME_MAY_SET = ("epochs", "log", "save", "threads")  # a resumed run keeps every other setting


def read_checkpoint(path: str) -> dict:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - a file that cannot be read is the user's input
        raise mhrl.UsageError(f"cannot read checkpoint '{path}' ({type(error).__name__})")
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise mhrl.UsageError(f"'{path}' is not a hiro.py checkpoint")
    return state


def main(argv: list[str] | None = None) -> int:
    """Train (or --resume) and log; the same rules as mhrl.py's, so that results/run.py runs either."""
    def parser_of(defaults: bool) -> argparse.ArgumentParser:
        parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                         argument_default=None if defaults else argparse.SUPPRESS)
        for field in dataclasses.fields(HiroSettings):
            parser.add_argument("--" + field.name.replace("_", "-"), type=type(field.default),
                                **({"default": field.default} if defaults else {}),
                                **({"choices": list(WORKERS)} if field.name == "worker" else
                                   {"choices": ["sparse", "dense"]} if field.name == "reward" else
                                   {"choices": ["auto", "fp32", "bf16"]} if field.name == "precision" else {}))
        parser.add_argument("--resume", metavar="CHECKPOINT", help="continue the run of a checkpoint "
                            f"(it may also be given {', '.join('--' + k for k in RESUME_MAY_SET)})")
        return parser

    args = vars(parser_of(defaults=True).parse_args(argv))
    given = vars(parser_of(defaults=False).parse_args(argv))
    resume = args.pop("resume")
    try:
        state = None
        if resume:
            state = read_checkpoint(resume)
            refused = sorted(set(given) - {"resume", *RESUME_MAY_SET})
            if refused:
                raise mhrl.UsageError(f"a resumed run keeps its settings; --{refused[0].replace('_', '-')} cannot be given")
            args = {**state["settings"], "save": resume, **{k: given[k] for k in RESUME_MAY_SET if k in given}}
        h = HiroSettings(**args)
        torch.set_num_threads(h.threads)
        hiro = Hiro(h)
    except mhrl.UsageError as error:
        raise SystemExit(f"hiro.py: error: {error}")
    try:
        if state is not None:
            hiro.load_state_dict(state)
        while hiro.epoch < h.epochs:
            row = hiro.train_epoch()
            print(f"epoch {row['epoch']:3d} | env steps {row['env_steps']:9d} | success "
                  f"{row['success_rate']:.3f} | {row['epoch_seconds']:.0f} s", flush=True)
            if h.save:  # the checkpoint first: a logged epoch can always be resumed
                hiro.save(h.save)
            if h.log:
                mhrl.write_csv(h.log, hiro.rows)
    finally:
        hiro.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
