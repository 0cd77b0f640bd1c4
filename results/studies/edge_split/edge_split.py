"""The edge split (tutorial Sec. 6.3): how much of the hierarchy's lead over the flat agent survives
a worker that is sent a new subgoal only every K steps (--replan-every), or a plan made D steps
before it acts on it (--plan-delay), and what each K saves.

    python results/studies/edge_split/edge_split.py measure CKPT [CKPT ...]   # rows of table.csv, beside this file
    python results/studies/edge_split/edge_split.py report                     # tables and verdicts, and the figure

`measure` evaluates each checkpoint in fp32 (as a device computes) on the same EVAL_EPISODES episodes
(the same reset seeds for every checkpoint and every K and D): a hierarchical one at every K in KS and
D in DS, a flat one once. It also times the checkpoint's own collection (run_episodes with exploration
noise, on the vector env of its schedule, one torch thread as in training) at each K, and counts what a
device receives per episode: ceil(T / K) subgoals of G float32 numbers, and as many states sent up.
Each row names the checkpoint, the code that trained it and the code that measured it, and the load
average of the machine while it ran (timings taken beside other runs are slower than idle ones).
The rows of a checkpoint measured again replace its old ones.

`report` prints, per env, the flat agent's score and, per K and D, the hierarchy's, each an IQM over
checkpoints with its 95% interval (results/stats.py), and the verdict of "hierarchy > flat" by the
rule of results/README.md; then the figure edge_split.png: success against K, one line per D, the flat
agent's score drawn across.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import os
import signal
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.dirname(os.path.dirname(HERE))
ROOT = os.path.dirname(RESULTS)
sys.path[:0] = [ROOT, RESULTS]
import mhrl  # noqa: E402  (the mhrl.py of this checkout)

TABLE = os.path.join(HERE, "table.csv")
FIGURE = os.path.join(HERE, "edge_split.png")
KS = [1, 2, 5, 10, 25, 50]
DS = [0, 1, 5]
EVAL_EPISODES = 100
EVAL_SEED = 0          # the episodes: np.random.default_rng([EVAL_SEED, 2]), as `mhrl.py --eval` draws them
TIMED_EPISODES = 3     # collection rounds (one episode in each env) timed per K
FLOAT_BYTES = 4
# A measurement alone keeps two cores at a load average of about 2 (its env processes); beside the two
# runs of a campaign it reads 4-6, and its timings are then up to 4x slower. Only rows below this count
# for the collection speed in the report.
IDLE_LOAD = 3.0


def collection_steps_per_second(trainer: "mhrl.Trainer", replan_every: int) -> float:
    """Env steps per second of the checkpoint's own collection (exploration noise, its vector env)."""
    rng, envs, info = np.random.default_rng(1), trainer.envs, trainer.info
    with mhrl.torch_threads(1):  # as Trainer.collect_cycle acts
        mhrl.run_episodes(trainer.agent, envs, info, rng, True, replan_every)  # warm-up
        tick = time.perf_counter()
        for _ in range(TIMED_EPISODES):
            mhrl.run_episodes(trainer.agent, envs, info, rng, True, replan_every)
    return TIMED_EPISODES * envs.num_envs * info.horizon / (time.perf_counter() - tick)


def measure(checkpoint: str) -> list[dict]:
    state = mhrl.load_checkpoint(checkpoint)
    trainer = mhrl.load_trained(checkpoint, state, eval_episodes=EVAL_EPISODES, seed=EVAL_SEED, threads=1,
                                precision="fp32")
    s, info = trainer.s, trainer.info
    base = {"env": s.env, "run": os.path.basename(checkpoint).removesuffix(".pt"), "agent": s.agent,
            "worker": s.worker, "reg": s.lam, "seed": s.seed, "epoch": state["training"]["epoch"],
            "env_steps": state["training"]["env_steps"], "preset": s.preset,
            "trained_precision": mhrl.settings_from_checkpoint(state).precision,  # s.precision is the fp32 we measure in
            "run_code": state.get("provenance", {}).get("code_sha256", ""),
            "study_code": mhrl.code_provenance()["code_sha256"], "eval_episodes": EVAL_EPISODES,
            "eval_seed": EVAL_SEED, "horizon": info.horizon}
    grid = [(k, d) for k in KS for d in DS] if s.agent == "hier" else [(1, 0)]
    rows = []
    try:
        trainer.open_envs()
        speed = {}
        for k, d in grid:
            trainer.agent.s = dataclasses.replace(s, replan_every=k, plan_delay=d)
            if k not in speed:
                speed[k] = collection_steps_per_second(trainer, k)
            tick = time.perf_counter()
            success = mhrl.evaluate(trainer.agent, trainer.eval_envs, info, EVAL_EPISODES,
                                    np.random.default_rng([EVAL_SEED, 2]))
            messages = math.ceil(info.horizon / k)
            row = {**base, "replan_every": k if s.agent == "hier" else "",
                   "plan_delay": d if s.agent == "hier" else "", "success_rate": success,
                   "messages_per_episode": messages if s.agent == "hier" else 0,
                   "bytes_down_per_episode": messages * info.goal_dim * FLOAT_BYTES if s.agent == "hier" else 0,
                   "bytes_up_per_episode": messages * info.state_dim * FLOAT_BYTES if s.agent == "hier" else 0,
                   "collection_steps_per_second": round(speed[k], 1),
                   "eval_seconds": round(time.perf_counter() - tick, 2),
                   "load_average": round(os.getloadavg()[0], 2)}
            rows.append(row)
            print(f"{base['run']}: K={row['replan_every'] or '-'} D={row['plan_delay'] if row['plan_delay'] != '' else '-'}"
                  f" success {success:.3f}, collection {speed[k]:.0f} steps/s", flush=True)
    finally:
        trainer.close()
    return rows


def read_table(path: str = TABLE) -> list[dict]:
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def write_table(rows: list[dict], path: str = TABLE) -> None:
    mhrl.write_csv(path, rows)


# --- Report --------------------------------------------------------------------------------------
def scores(rows: list[dict], **where) -> np.ndarray:
    return np.array([float(r["success_rate"]) for r in rows if all(str(r[k]) == str(v) for k, v in where.items())])


def report(rows: list[dict], figure: str = FIGURE) -> list[str]:
    import stats  # results/stats.py: the IQM, its interval and the verdict rule
    lines, shown = [], []
    for env in dict.fromkeys(r["env"] for r in rows):
        mine = [r for r in rows if r["env"] == env]
        flat = scores(mine, agent="flat")
        hier_runs = sorted({r["run"] for r in mine if r["agent"] == "hier"})
        codes = sorted({r["run_code"] for r in mine})
        try:  # the provenance rule of results/README.md, for the code that trained and the code that measured
            for column in ("run_code", "study_code"):
                stats.code_class([{"code_sha256": [r[column]]} for r in mine])
        except stats.DifferentCode as error:
            lines += [f"## {env}: {error}", ""]
            continue
        shown.append(env)
        lines += [f"## {env}: {len(hier_runs)} hierarchical checkpoint{'s' * (len(hier_runs) != 1)} "
                  f"({', '.join(hier_runs)}), {len(flat)} flat; trained by code {', '.join(codes)}; "
                  f"{EVAL_EPISODES} episodes each", "",
                  "| K | D | bytes down / episode | collection steps/s (idle) | hierarchy: IQM [95% CI] | flat: IQM [95% CI] "
                  "| hierarchy > flat |", "|---|---|---|---|---|---|---|"]
        flat_interval = stats.iqm_interval(flat, "edge split", env, "flat") if len(flat) else None
        for k in KS:
            for d in DS:
                hier = scores(mine, agent="hier", replan_every=k, plan_delay=d)
                if not len(hier):
                    continue
                cell = [r for r in mine if r["agent"] == "hier" and r["replan_every"] == str(k) and r["plan_delay"] == str(d)]
                hier_interval = stats.iqm_interval(hier, "edge split", env, "hier", f"K={k}", f"D={d}")
                enough = len(hier) >= stats.SEEDS_FOR_A_VERDICT and len(flat) >= stats.SEEDS_FOR_A_VERDICT
                rule = (stats.verdict(">", hier_interval[1:], flat_interval[1:]) if enough
                        else f"pending ({len(hier)} and {len(flat)} checkpoints; a verdict needs "
                             f"{stats.SEEDS_FOR_A_VERDICT} each)")
                lines.append(f"| {k} | {d} | {cell[0]['bytes_down_per_episode']} | {idle_speed(cell)} | "
                             f"{stats.fmt(*hier_interval)} | "
                             f"{stats.fmt(*flat_interval) if flat_interval else '—'} | {rule} |")
        lines += [f"Collection steps/s (idle): the median over the checkpoints measured with a load average below "
                  f"{IDLE_LOAD:g} (nothing else running), — where each ran beside other runs; flat: "
                  f"{idle_speed([r for r in mine if r['agent'] == 'flat'])}.", ""]
    if shown:
        plot(rows, shown, figure)
        lines.append(f"figure: {os.path.relpath(figure, ROOT)}")
    return lines


def idle_speed(rows: list[dict]) -> str:
    idle = [float(r["collection_steps_per_second"]) for r in rows if float(r.get("load_average") or 0) < IDLE_LOAD]
    return f"{np.median(idle):.0f}" if idle else "—"


def plot(rows: list[dict], envs: list[str], figure: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import stats
    panels, axes = len(envs), None
    fig, axes = plt.subplots(1, panels, figsize=(max(7.5, 5.5 * panels), 4.4), squeeze=False)
    for ax, env in zip(axes[0], envs):
        mine = [r for r in rows if r["env"] == env]
        flat = scores(mine, agent="flat")
        n_hier = len({r["run"] for r in mine if r["agent"] == "hier"})
        for d, colour in zip(DS, ["tab:green", "tab:orange", "tab:red"]):
            ks = [k for k in KS if len(scores(mine, agent="hier", replan_every=k, plan_delay=d))]
            if not ks:
                continue
            cells = [stats.iqm_interval(scores(mine, agent="hier", replan_every=k, plan_delay=d),
                                        "edge split", env, "hier", f"K={k}", f"D={d}") for k in ks]
            ax.plot(ks, [c[0] for c in cells], "o-", color=colour,
                    label=f"hierarchy, D = {d} ({n_hier} checkpoint{'s' * (n_hier != 1)})")
            ax.fill_between(ks, [c[1] for c in cells], [c[2] for c in cells], color=colour, alpha=0.15)
        if len(flat):
            point, low, high = stats.iqm_interval(flat, "edge split", env, "flat")
            ax.axhline(point, color="tab:blue", label=f"flat ({len(flat)} checkpoint{'s' * (len(flat) != 1)})")
            ax.axhspan(low, high, color="tab:blue", alpha=0.1)
        if env in stats.CHANCE:
            ax.axhline(stats.CHANCE[env], color="0.3", ls=":", lw=1.2, label=f"chance, zero action ({stats.CHANCE[env]:g})")
        ax.set_xscale("log")
        ax.set_xticks(KS, [str(k) for k in KS])
        ax.set_xlabel("K: a new subgoal every K steps (--replan-every)")
        ax.set_ylabel("success rate (IQM over checkpoints)")
        ax.set_title(env, fontsize=10)
        ax.set_ylim(-0.02, 1.02)
        ax.legend(fontsize=8)
    fig.suptitle("The edge split: the worker acts on a subgoal planned every K steps, D steps late\n"
                 "(bands: 95% intervals over checkpoints)", fontsize=10)
    fig.tight_layout()
    fig.savefig(figure, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    measure_parser = commands.add_parser("measure", help="evaluate checkpoints, add their rows to the table")
    measure_parser.add_argument("checkpoints", nargs="+")
    measure_parser.add_argument("--table", default=TABLE)
    report_parser = commands.add_parser("report", help="the tables, verdicts and figure from the table")
    report_parser.add_argument("--table", default=TABLE)
    report_parser.add_argument("--figure", default=FIGURE)
    args = parser.parse_args(argv)
    try:
        if args.command == "measure":
            for checkpoint in args.checkpoints:
                new = measure(checkpoint)
                runs = {r["run"] for r in new}
                write_table([r for r in read_table(args.table) if r["run"] not in runs] + new, args.table)
            return 0
        print("\n".join(report(read_table(args.table), args.figure)))
        return 0
    except mhrl.UsageError as error:
        print(f"edge_split.py: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `| head` ends the report quietly (not in main: tests call it)
    sys.exit(main())
