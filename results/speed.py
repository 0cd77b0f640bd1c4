"""Speed figures: mhrl's update against a plain one computing the same maths, mhrl's update in fp32
against the same update with bf16 matrix products (--precision bf16), and whole epochs.

    python results/speed.py [--threads 2] [--repeats 20] [--batch-size 1024]
    python results/speed.py --threads 1 --profile bf16     # torch.profiler's table of five bf16 updates
    python results/speed.py --epoch FetchPush-v4 [--threads 2] [-- MHRL FLAGS]

--epoch times one epoch of each comma-separated env at mhrl's settings (the authors' by default; the
flags after -- are mhrl.py's, and a --preset's schedule is each env family's): the collect / update /
eval split, env steps/s, updates/s, GFLOP per update and GFLOPS; with --precision auto, each env in
fp32 and, where the CPU has bf16 products in hardware, in bf16 too.

The plain update follows Algorithm 1 literally: each Q in its own critic call, e2(s, g) recomputed
by the decoder, worker and planner steps, weight gradients for every parameter (only the
optimiser of the network being trained steps), and Adam's default (non-fused) step. Both start from
the same weights and minibatch; the script checks that they reach the same losses and parameters
(up to float rounding: Adam divides by the gradient's running scale, so a rounding difference in a
near-zero gradient can move a parameter by up to a few learning rates), then prints GFLOP per update (counted by torch) and milliseconds per update,
each variant timed in alternation so that machine noise hits both alike.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import os
import signal
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import mhrl  # noqa: E402


def plain_update(agent: mhrl.Agent, batch: dict, triplets: dict) -> dict:
    s, gamma, critic, worker = agent.s, agent.s.gamma, agent.critic, agent.worker
    state, next_state = agent.state_norm(batch["state"]), agent.state_norm(batch["next_state"])
    goal, action, reward = agent.goal_norm(batch["goal"]), torch.from_numpy(batch["action"]), torch.from_numpy(batch["reward"])
    state_i, state_j = agent.state_norm(triplets["state_i"]), agent.state_norm(triplets["state_j"])
    action_i, action_j = torch.from_numpy(triplets["action_i"]), torch.from_numpy(triplets["action_j"])
    goal_j, goal_k = agent.goal_norm(triplets["goal_j"]), agent.goal_norm(triplets["goal_k"])
    span = torch.from_numpy(triplets["span"])
    clip = (-1.0 / (1.0 - gamma), 0.0)

    def step(name, loss):  # gradients reach every parameter; only `name`'s optimiser steps
        optimiser = agent.optimisers[name]
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()

    # Critic, Eq. (2): four separate critic calls.
    y = (reward + gamma * agent.critic_target(next_state, agent.worker_target(next_state, goal), goal).detach()).clamp(*clip)
    q_ik = agent.critic_target(state_i, action_i, goal_k).detach().clamp(*clip)
    q = critic(state, action, goal)
    regulariser = ((critic(state_i, action_i, goal_j) + critic(state_j, action_j, goal_k) - q_ik) ** 2 / span ** 2).mean()
    l_critic = F.mse_loss(q, y) + s.lam * regulariser
    step("critic", l_critic)
    # Decoder, Eq. (4).
    l_decoder = F.mse_loss(agent.decoder(critic.encode_goal(state, goal).detach()), goal)
    step("decoder", l_decoder)
    # Planner, Eq. (8): every distance on its own, every latent recomputed.
    z_w = critic.encode_goal(state, goal).detach()
    z1 = critic.encode_state_action(state, worker(state, goal)).detach()
    objective = 0
    for _ in range(s.hops):
        z_sub = agent.planner(z1, z_w)
        objective = objective - critic.latent_distance(z_sub, z_w)
        z_w = z_sub
        z1 = critic.encode_state_action(state, worker(state, agent.decoder(z_w)))
    objective = objective - critic.latent_distance(z1, z_w)
    step("planner", -objective.mean())
    # Worker, Eq. (3).
    policy_action = worker(state, goal)
    l_worker = -critic(state, policy_action, goal).mean() + s.action_penalty * (policy_action ** 2).mean()
    step("worker", l_worker)
    return {"critic_loss": l_critic.detach(), "decoder_loss": l_decoder.detach(),
            "planner_loss": (-objective.mean()).detach(), "worker_loss": l_worker.detach()}


def gemm_gflops(dtype: torch.dtype, n: int = 4096, repeats: int = 5) -> float:
    """The machine's plain matrix-product rate: the best of `repeats` (n x n) @ (n x n) products."""
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    a @ b  # warm-up: the library picks its kernel and allocates
    best = min(timed(lambda: a @ b) for _ in range(repeats))
    return 2 * n ** 3 / best / 1e9


def timed(run) -> float:
    tick = time.perf_counter()
    run()
    return time.perf_counter() - tick


def bf16_engine() -> str:
    """What runs a bf16 product here: Intel's matrix engine, AVX-512's bf16 dot products, or emulation."""
    return "AMX" if mhrl.cpu_has_amx_bf16() else "AVX512-BF16" if mhrl.cpu_has_bf16_products() else "emulated"


def count_update_flops(trainer: "mhrl.Trainer") -> float:
    """Matrix-multiply FLOPs (forward and backward) of one update, counted by torch on a copy of the
    agent, so that the run being measured is not changed by the count."""
    agent, rng, s, buffer = copy.deepcopy(trainer.agent), np.random.default_rng(0), trainer.s, trainer.buffer
    batch = mhrl.sample_her_transitions(buffer.data, buffer.size, s.batch_size, rng, s.relabel_prob, trainer.reward_fn)
    triplets = mhrl.sample_triplets(buffer.data, buffer.size, s.batch_size, rng) if s.lam > 0 else None
    with FlopCounterMode(display=False) as counter:
        agent.update(batch, triplets)
    return counter.get_total_flops()


def epoch_benchmark(env_ids: list[str], mhrl_args: list[str], threads: int) -> None:
    """One epoch per env and precision, each timed by the log row it makes."""
    settings, given = mhrl.parse_args([*mhrl_args, "--threads", str(threads)])
    auto = settings.precision == "auto"
    precisions = (["fp32", "bf16"] if mhrl.cpu_has_bf16_products() else ["fp32"]) if auto else [settings.precision]
    runs = [mhrl.apply_preset(dataclasses.replace(settings, env=env_id, epochs=1, precision=precision), given)
            for env_id in env_ids for precision in precisions]  # every env's settings checked before any epoch
    for s in runs:
        mhrl.check_settings(s)
    torch.set_num_threads(threads)
    print(f"one epoch each: --agent {settings.agent} --worker {settings.worker} --hops {settings.hops} "
          f"--reg {settings.lam:g} --vector {settings.vector}, {settings.preset} preset, {threads} torch threads; "
          f"bf16 products: {bf16_engine()}")
    print(f"{'env':34s} {'prec':>5s} {'epoch s':>7s} {'collect':>7s} {'update':>7s} {'eval':>6s} {'steps/s':>8s} "
          f"{'upd/s':>7s} {'ms/upd':>7s} {'GFLOP/u':>7s} {'GFLOPS':>7s}  schedule", flush=True)
    for s in runs:
        trainer = mhrl.Trainer(s)
        try:
            row = trainer.train()[-1]
            gflop = count_update_flops(trainer) / 1e9
        finally:
            trainer.close()
        picked = "  <- auto" if auto and mhrl.resolve_precision("auto", s.batch_size) == s.precision else ""
        print(f"{s.env:34s} {s.precision:>5s} {row['epoch_seconds']:7.1f} {row['collect_seconds']:7.1f} "
              f"{row['update_seconds']:7.1f} {row['eval_seconds']:6.1f} {row['env_steps'] / row['collect_seconds']:8.0f} "
              f"{row['updates'] / row['update_seconds']:7.2f} {1000 * row['update_seconds'] / row['updates']:7.1f} "
              f"{gflop:7.2f} {gflop * row['updates'] / row['update_seconds']:7.1f}  {s.cycles} cycles x "
              f"{s.episodes} episodes x {s.updates} updates of {s.batch_size}, {s.eval_episodes} eval episodes{picked}",
              flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(usage="%(prog)s [--threads N] [--repeats N] [--profile P] "
                                     "[--epoch ENV[,ENV...] [-- MHRL FLAGS]]")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--profile", choices=["fp32", "bf16"], help="print torch.profiler's table of 5 updates and stop")
    parser.add_argument("--epoch", metavar="ENVS", help="comma-separated env ids: time one epoch of each")
    parser.add_argument("--batch-size", type=int, default=1024, help="the updates' minibatch (the authors': 1024)")
    argv = sys.argv[1:]
    mhrl_args = argv[argv.index("--") + 1:] if "--" in argv else []
    args = parser.parse_args(argv[:argv.index("--")] if "--" in argv else argv)
    if args.epoch:
        try:
            return epoch_benchmark([e.strip() for e in args.epoch.split(",")], mhrl_args, args.threads)
        except mhrl.UsageError as error:
            raise SystemExit(f"speed.py: error: {error}")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    settings = mhrl.Settings(batch_size=args.batch_size)  # the authors' settings: hier, small worker, 2 hops, lambda 1
    info = mhrl.EnvInfo("FetchPush-v4", 25, 3, 4, 1.0, 50, 0.0, "is_success", False)
    fast = mhrl.Agent(settings, info)
    plain, plain_fused, fast_bf16, fast_twin, fast_autocast = (copy.deepcopy(fast) for _ in range(5))
    mhrl.use_matmul_precision(fast_bf16, "bf16")
    for name, optimiser in plain.optimisers.items():  # Adam's default step, as a plain implementation has
        plain.optimisers[name] = torch.optim.Adam(getattr(plain, name).parameters(), lr=settings.lr)

    rng = np.random.default_rng(0)
    n, T = 200, info.horizon
    episodes = {"state": rng.standard_normal((n, T + 1, 25)).astype(np.float32),
                "achieved_goal": rng.standard_normal((n, T + 1, 3)).astype(np.float32),
                "goal": rng.standard_normal((n, T, 3)).astype(np.float32),
                "action": rng.uniform(-1, 1, (n, T, 4)).astype(np.float32)}
    for agent in (fast, plain, plain_fused, fast_bf16, fast_twin, fast_autocast):
        agent.update_normalisers(episodes, np.random.default_rng(1), lambda a, g: -np.ones(len(a)))

    def reward_fn(achieved, goal):
        return -(np.linalg.norm(achieved - goal, axis=-1) > 0.5).astype(np.float64)

    def minibatch(seed):
        r = np.random.default_rng(seed)
        return (mhrl.sample_her_transitions(episodes, n, settings.batch_size, r, 0.8, reward_fn),
                mhrl.sample_triplets(episodes, n, settings.batch_size, r))

    # Same maths: from the same weights and data, both updates give the same losses and weights.
    for seed in range(3):
        losses_fast, losses_plain = fast.update(*minibatch(seed)), plain_update(plain, *minibatch(seed))
        for key in losses_plain:
            assert torch.allclose(losses_fast[key], losses_plain[key], rtol=1e-4, atol=1e-5), key
    worst = max((p - q).abs().max().item() for name in mhrl.Agent.NETWORKS
                for p, q in zip(getattr(fast, name).parameters(), getattr(plain, name).parameters()))
    print(f"same maths: losses agree over 3 updates, largest parameter difference {worst:.2e}")
    # bf16 products: the same losses up to bf16 rounding of the products (fp32 heads, distances, losses).
    losses_bf16, losses_fp32 = fast_bf16.update(*minibatch(50)), fast_twin.update(*minibatch(50))
    relative = {k: abs(float(losses_bf16[k] - losses_fp32[k])) / max(1e-8, abs(float(losses_fp32[k]))) for k in losses_fp32}
    print("bf16 against fp32, one update from the same weights, relative loss difference: "
          + ", ".join(f"{k.replace('_loss', '')} {v:.1e}" for k, v in relative.items()))
    # What --precision bf16 avoids: autocast around the whole update rounds heads, Q and losses to bf16.
    with torch.autocast("cpu", dtype=torch.bfloat16):
        losses_autocast = fast_autocast.update(*minibatch(50))
    print("planner / worker loss of that update: fp32 " + " / ".join(f"{float(losses_fp32[k]):.4f}" for k in
          ["planner_loss", "worker_loss"]) + ", --precision bf16 " + " / ".join(f"{float(losses_bf16[k]):.4f}" for k in
          ["planner_loss", "worker_loss"]) + ", torch.autocast over the whole update " + " / ".join(
          f"{float(losses_autocast[k]):.4f}" for k in ["planner_loss", "worker_loss"]))
    print(f"bf16 products on this CPU: {bf16_engine()}")

    if args.profile:  # where an update's time goes, by operator
        from torch.profiler import profile
        agent = fast_bf16 if args.profile == "bf16" else fast
        data = [minibatch(200 + i) for i in range(5)]
        with profile() as profiler:
            for batch in data:
                agent.update(*batch)
        print(profiler.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))
        return

    variants = [("plain", lambda b: plain_update(plain, *b)),
                ("plain + fused Adam", lambda b: plain_update(plain_fused, *b)),
                ("mhrl", lambda b: fast.update(*b)),
                ("mhrl bf16", lambda b: fast_bf16.update(*b))]
    flops = {}
    for label, run in variants:
        with FlopCounterMode(display=False) as counter:
            run(minibatch(99))
        flops[label] = counter.get_total_flops() / 1e9
    seconds = {label: [] for label, _ in variants}
    for repeat in range(args.repeats):
        data = minibatch(100 + repeat)
        for label, run in variants:
            tick = time.perf_counter()
            run(data)
            seconds[label].append(time.perf_counter() - tick)
    # The share of the machine that an update reaches: against a large plain product of its own dtype.
    peak = {"fp32": gemm_gflops(torch.float32)}
    if mhrl.cpu_has_bf16_products():  # emulated bf16 products have no peak worth comparing with
        peak["bf16"] = gemm_gflops(torch.bfloat16)
    print(f"plain 4096 x 4096 matrix product, {args.threads} torch threads: "
          + ", ".join(f"{dtype} {rate:.0f} GFLOPS" for dtype, rate in peak.items()))
    print(f"hierarchical update, batch {settings.batch_size}, {args.threads} torch threads, "
          f"median of {args.repeats}:")
    for label, _ in variants:
        ms = 1000 * float(np.median(seconds[label][2:] or seconds[label]))
        rate, dtype = flops[label] / ms * 1000, "bf16" if "bf16" in label else "fp32"
        share = f"  {100 * rate / peak[dtype]:4.1f}% of the {dtype} product's rate" if dtype in peak else ""
        print(f"  {label:18s}  {flops[label]:6.2f} GFLOP  {ms:7.1f} ms  {rate:6.1f} GFLOPS{share}")


if __name__ == "__main__":
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `| head` ends it quietly, as it ends Unix tools
    main()
