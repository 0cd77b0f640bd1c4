"""Choosing the laptop schedule (`--preset laptop`) by measurement.

    pip install -r results/requirements.txt        # ray[tune] (Tune needs pyarrow), rliable, ...
    python results/studies/laptop_preset/tune_laptop.py --env PointMaze_Medium_Diverse_GR-v3 --agent hier --minutes 30
    python results/studies/laptop_preset/tune_laptop.py --env FetchPush-v4 --agent hier --dry-run  # trials, not run
    cd results/studies/laptop_preset && python tune_laptop.py --replot tune_laptop/fetchpush_hier  # its figure again

Which schedule gives the most success after M minutes of wall clock on two CPU cores? Each trial
trains one mhrl.py run (`--agent hier --worker small --reg 1`, or `--agent flat --worker small`)
with one schedule: episodes per cycle, cycles per epoch, updates per cycle, batch size, evaluation
episodes, vector-env mode and torch threads. Nothing else changes between trials: not the method's
maths (network sizes, lr, gamma, rho, HER, lambda, hops), not the seed (every trial uses --seed,
default 0). The trials are the reference schedules (the authors'; this project's results/ schedule
for the env's family), then distinct random points of the search space, drawn with the study's seed.

Ray Tune runs them, one CPU each (--threads 1), so two at a time on two cores. A trial launches
`python <snapshot of mhrl.py> <flags> --log <trial>/log.csv --save <checkpoint> --minutes M --epochs
1000` in a subprocess of its own process group, polls the log and reports each epoch's row to Tune
(success_rate, minutes = wall_seconds / 60, env_steps, updates). ASHA (asynchronous successive
halving) compares trials at milestones of wall-clock minutes (M/6, M/3, 2M/3: 5, 10, 20 for M = 30)
and stops a trial whose success there is below the median of the trials that reached it before;
a stopped trial's mhrl.py and its env processes get SIGTERM, then SIGKILL after a few seconds.

Written to --out: search_space.json (space, trials, ASHA settings, the command), trials/<label>/log.csv
(each trial's mhrl.py log), trials.csv (one row per trial), best.txt (the winner's flags and the
commands to run and measure it) and, beside the folder, <out>.png (every trial's success against
minutes). Everything else goes to --runs-dir, outside the work tree: the checkpoints (they hold the
replay buffer), the mhrl.py snapshot, each trial's command, output and how it ended
(<label>.command, <label>.out, <label>.status.json), and Ray Tune's own state (ray_tune/).
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import io
import itertools
import json
import math
import os
import random
import shlex
import shutil
import signal
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.dirname(os.path.dirname(HERE))
MHRL = os.path.join(os.path.dirname(RESULTS), "mhrl.py")
sys.path.insert(0, RESULTS)  # results/stats.py, results/launch.py
POLL_SECONDS = 2.0   # how often a trial reads its run's log
STOP_GRACE = 5.0     # seconds between SIGTERM and SIGKILL when a trial ends its run

# Schedule settings and their mhrl.py flags: the only things a trial may vary.
SCHEDULE = {"episodes": "--episodes", "cycles": "--cycles", "updates": "--updates",
            "batch_size": "--batch-size", "eval_episodes": "--eval-episodes", "vector": "--vector",
            "threads": "--threads"}
# Two cores, two trials at a time: one torch thread each, the envs stepped in the trial's own process
# ('async', a process per env, would oversubscribe two cores with up to 20 envs). The studies of
# 2026-12-14 also tried mhrl's former 'shards' (a process per core); their search_space.json says so.
SPACE = {"episodes": [2, 4, 8, 20], "cycles": [10, 25, 50], "updates": [10, 20, 40, 80],
         "batch_size": [256, 512, 1024], "eval_episodes": [20, 50], "vector": ["sync"], "threads": [1]}
# The authors' schedule (mhrl.py's defaults). Its 100 evaluation episodes become 50 here, the most
# the study uses (the final measurement evaluates 100).
AUTHORS = {"label": "authors", "episodes": 20, "cycles": 50, "updates": 40, "batch_size": 1024,
           "eval_episodes": 50, "vector": "sync", "threads": 1}
# The 1%-budget schedule of the first results/ runs, for each env family.
PROJECT = {"Fetch": {"label": "project", "episodes": 2, "cycles": 50, "updates": 40, "batch_size": 256,
                     "eval_episodes": 20, "vector": "sync", "threads": 1},
           "PointMaze": {"label": "project", "episodes": 2, "cycles": 10, "updates": 40, "batch_size": 256,
                         "eval_episodes": 20, "vector": "sync", "threads": 1}}
AGENTS = {"hier": ["--agent", "hier", "--worker", "small", "--reg", "1"],
          "flat": ["--agent", "flat", "--worker", "small"]}
# Flags --extra may not set: the schedule, the run's files and clock, and what a study fixes.
NOT_EXTRA = {"--" + name.replace("_", "-") for name in SCHEDULE} | {
    "--env", "--agent", "--worker", "--reg", "--seed", "--log", "--save", "--minutes", "--epochs",
    "--resume", "--eval", "--benchmark", "--overwrite", "--precision"}
TARGET = 0.5  # the preset's target: mean success >= 0.5 within the budget (measured later, 100 episodes)


# --- The trials -------------------------------------------------------------------------------------
def family(env: str) -> str:
    return "Fetch" if env.startswith("Fetch") else "PointMaze" if env.startswith("PointMaze") else ""


def choose_trials(space: dict, references: list[dict], samples: int, seed: int) -> list[dict]:
    """The references first, then distinct points of the space's grid in a random order drawn with
    `seed` (no schedule is run twice). Each trial is a dict of the SCHEDULE keys and a label."""
    trials = [dict(point) for point in references[:samples]]
    for i, trial in enumerate(trials):
        trial.setdefault("label", f"point{i}")
    grid = [dict(zip(space, values)) for values in itertools.product(*space.values())]
    random.Random(seed).shuffle(grid)
    taken = [{k: t[k] for k in SCHEDULE} for t in trials]
    for point in grid:
        if len(trials) >= samples:
            break
        if point not in taken:
            trials.append({"label": f"random{len(trials):02d}", **point})
            taken.append(point)
    return trials


def schedule_flags(trial: dict) -> list[str]:
    return [part for key, flag in SCHEDULE.items() for part in (flag, str(trial[key]))]


def trial_flags(study: dict, trial: dict) -> list[str]:
    """Everything but the run's files, clock and epochs: what the winner is re-run with."""
    return ["--env", study["env"], *AGENTS[study["agent"]], "--seed", str(study["seed"]),
            *schedule_flags(trial), "--precision", "auto", *study["extra"]]


def trial_files(study: dict, label: str) -> dict[str, str]:
    """A trial's files: its log in the study folder (--out); the rest in --runs-dir."""
    kept = os.path.join(study["runs_dir"], label)
    return {"log": os.path.join(study["out"], "trials", label, "log.csv"), "checkpoint": kept + ".pt",
            "command": kept + ".command", "output": kept + ".out", "status": kept + ".status.json"}


def trial_command(study: dict, trial: dict) -> list[str]:
    files = trial_files(study, trial["label"])
    return [sys.executable, study["snapshot"], *trial_flags(study, trial), "--log", files["log"],
            "--save", files["checkpoint"], "--minutes", f"{study['minutes']:g}", "--epochs", "1000"]


# --- One trial: an mhrl.py run in a subprocess, its log read as it grows --------------------------
# The run gets SIGTERM when the Ray worker that started it dies, however it dies, so even a killed
# worker leaves no training run behind: results/launch.py says how, and why not by a preexec_fn.


def read_rows(path: str) -> list[dict]:
    """The log's complete rows (a row being appended shows up on the next read)."""
    try:
        with open(path, newline="") as f:
            text = f.read()
    except FileNotFoundError:
        return []
    return list(csv.DictReader(io.StringIO(text[:text.rfind("\n") + 1])))


def end_process_group(process: subprocess.Popen) -> None:
    """SIGTERM to the run and its env processes (its own process group), SIGKILL to whatever is
    left after STOP_GRACE seconds, then reap the run."""
    group = process.pid  # the run leads a process group of its own
    try:
        os.killpg(group, signal.SIGTERM)
    except ProcessLookupError:  # the whole group has ended already
        process.wait()
        return
    deadline = time.monotonic() + STOP_GRACE
    while time.monotonic() < deadline:
        process.poll()  # reap the run as soon as it exits: a zombie still counts as a member
        try:
            os.killpg(group, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        try:
            os.killpg(group, signal.SIGKILL)
        except ProcessLookupError:
            pass
    process.wait()


class TrialRun:
    """One trial's mhrl.py run. step() blocks until the log has a row the trial has not yet
    reported, and returns it as Tune metrics; end() stops the run if it still runs and records how
    the trial ended in its status file (trial_files: <label>.status.json in --runs-dir)."""

    def __init__(self, study: dict, trial: dict):
        self.study, self.trial = study, trial
        self.budget = study["minutes"]
        self.files = trial_files(study, trial["label"])
        self.log = self.files["log"]
        os.makedirs(os.path.dirname(self.log), exist_ok=True)
        os.makedirs(study["runs_dir"], exist_ok=True)
        if RESULTS not in sys.path:  # a Ray worker: it imports this file's modules, not its sys.path
            sys.path.insert(0, RESULTS)
        import launch  # results/launch.py
        command = trial_command(study, trial)
        with open(self.files["command"], "w") as f:
            f.write(shlex.join(command) + "\n")
        self.parent_death_signal = launch.can_die_with_parent()
        if self.parent_death_signal:
            command = launch.dying_with_parent(command)
        self.output = open(self.files["output"], "w")
        self.started = time.monotonic()
        self.process = subprocess.Popen(command, cwd=study["runs_dir"], stdout=self.output,
                                        stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
        self.seen = self.reported = self.over_budget = 0  # log rows read, reported, beyond the budget
        self.pending: list[dict] = []  # read, not yet reported (Tune takes one result per step)
        self.last: dict | None = None  # the last row reported
        self.ended = False

    def metrics(self, row: dict) -> dict:
        return {"success_rate": float(row["success_rate"]), "minutes": float(row["wall_seconds"]) / 60,
                "env_steps": int(row["env_steps"]), "updates": int(row["updates"]), "epoch": int(row["epoch"]),
                "elapsed_minutes": (time.monotonic() - self.started) / 60, "precision": row.get("precision", "")}

    def step(self) -> dict:
        """The next result: the oldest row not yet reported, waiting for the log to grow if need be."""
        hung_after = 60 * (2 * self.budget + 10)  # a run that should long have stopped itself
        while not self.pending:
            code = self.process.poll()  # before reading: a run that has ended has written all its rows
            rows = read_rows(self.log)
            for row in rows[self.seen:]:
                # --minutes M stops the run at the first epoch end after M minutes, so its last row
                # may lie beyond the budget: kept in the log, not reported.
                if float(row["wall_seconds"]) <= 60 * self.budget:
                    self.pending.append(row)
                else:
                    self.over_budget += 1
            self.seen = len(rows)
            if self.pending:
                break
            if code is not None:
                if code != 0:
                    raise RuntimeError(f"mhrl.py exited with code {code}: {self.tail()}")
                return self.final_result()
            if time.monotonic() - self.started > hung_after:
                self.end()
                raise RuntimeError(f"mhrl.py still ran after {hung_after / 60:.0f} min: {self.tail()}")
            time.sleep(POLL_SECONDS)
        self.last, self.reported = self.pending.pop(0), self.reported + 1
        return self.metrics(self.last)

    def final_result(self) -> dict:
        """The run ended by itself. Tune needs a last result: the last row again, marked done. A
        schedule whose first epoch outlasts the budget measured nothing within it: for ASHA and the
        ranking it scores 0 (trials.csv leaves its success blank and says why)."""
        if self.last is None:
            result = {"success_rate": 0.0, "minutes": self.budget, "env_steps": 0, "updates": 0, "epoch": 0,
                      "elapsed_minutes": (time.monotonic() - self.started) / 60, "precision": ""}
        else:
            result = self.metrics(self.last)
        return {**result, "done": True}

    def tail(self, lines: int = 3) -> str:
        self.output.flush()
        with open(self.files["output"], errors="replace") as f:
            return " | ".join(line.strip() for line in f.read().splitlines()[-lines:])

    def end(self) -> None:
        if self.ended:
            return
        self.ended = True
        still_running = self.process.poll() is None
        if still_running:
            end_process_group(self.process)
        else:  # its env processes, should any have outlived it
            try:
                os.killpg(self.process.pid, 0)
                end_process_group(self.process)
            except ProcessLookupError:
                pass
        self.output.close()
        status = {"ended": "stopped by Tune" if still_running else "by itself",
                  "pid": self.process.pid, "returncode": self.process.returncode,
                  "elapsed_minutes": (time.monotonic() - self.started) / 60,
                  "reported_rows": self.reported, "rows_beyond_budget": self.over_budget,
                  "parent_death_signal": self.parent_death_signal,
                  "last_reported_minutes": float(self.last["wall_seconds"]) / 60 if self.last else None}
        with open(self.files["status"], "w") as f:
            json.dump(status, f, indent=1)


def make_trainable():
    """The Tune trainable: a class, so that Tune calls cleanup() when it stops a trial (ASHA)."""
    from ray import tune

    class LaptopTrial(tune.Trainable):
        def setup(self, config: dict, study: dict | None = None):
            self.run = TrialRun(study, config)

        def step(self) -> dict:
            return self.run.step()

        def cleanup(self):
            self.run.end()

    return LaptopTrial


def make_scheduler(study: dict):
    """ASHA on wall-clock minutes that remembers which trials it stopped, and when."""
    from ray.tune.schedulers import ASHAScheduler, TrialScheduler

    class RecordingASHA(ASHAScheduler):
        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.stopped: dict[str, float] = {}  # label -> minutes of the result it stopped at

        def on_trial_result(self, tune_controller, trial, result):
            action = super().on_trial_result(tune_controller, trial, result)
            if action == TrialScheduler.STOP and result.get("minutes", math.inf) < self._max_t:
                self.stopped[trial.config["label"]] = result["minutes"]
            return action

    asha = study["asha"]
    return RecordingASHA(time_attr=asha["time_attr"], max_t=asha["max_t"], grace_period=asha["grace_period"],
                         reduction_factor=asha["reduction_factor"])


def rungs(grace: float, max_t: float, reduction_factor: float) -> list[float]:
    """ASHA's milestones, as Ray's single bracket places them: grace * rf^k below max_t."""
    count = int(math.log(max_t / grace) / math.log(reduction_factor) + 1)
    return [grace * reduction_factor ** k for k in range(count) if grace * reduction_factor ** k < max_t]


# --- After the study: trials.csv, best.txt, the summary --------------------------------------------
def per_second(row: dict | None, counter: str, seconds: float):
    return round(int(row[counter]) / seconds, 2) if row and seconds else ""


def summarise_trial(study: dict, trial: dict, stopped_at: float | None, error: str) -> dict:
    files = trial_files(study, trial["label"])
    rows = read_rows(files["log"])
    in_budget = [r for r in rows if float(r["wall_seconds"]) <= 60 * study["minutes"]]
    try:
        with open(files["status"]) as f:
            status = json.load(f)
    except (FileNotFoundError, json.JSONDecodeError):
        status = {}
    last = in_budget[-1] if in_budget else None
    total = {k: sum(float(r[k]) for r in in_budget) for k in ["collect_seconds", "update_seconds", "eval_seconds"]}
    wall = float(last["wall_seconds"]) if last else 0.0
    if error:
        outcome = "error: " + error.strip().splitlines()[-1][:200]
    elif stopped_at is not None:
        outcome = f"stopped by ASHA at {stopped_at:.3g} min"
    elif not status:  # a trial ends by writing its status; an interrupted study may end it first
        outcome = "stopped before the budget (the study was interrupted)" if rows else "not run"
    elif status["ended"] != "by itself":
        outcome = "stopped before the budget (the study was interrupted)"
    elif not in_budget:
        outcome = "no evaluation within the budget"
    else:
        outcome = "ran to the budget"
    return {"label": trial["label"], **{k: trial[k] for k in SCHEDULE},
            "final_success": last["success_rate"] if last else "",
            "best_success": max(float(r["success_rate"]) for r in in_budget) if in_budget else "",
            "final_success_flat_acting": last.get("success_rate_flat_acting", "") if last else "",
            "minutes": round(wall / 60, 3) if last else "", "epochs": len(in_budget),
            "env_steps": last["env_steps"] if last else "", "total_updates": last["updates"] if last else "",
            "updates_per_env_step": round(int(last["updates"]) / int(last["env_steps"]), 4) if last else "",
            "env_steps_per_second": per_second(last, "env_steps", total["collect_seconds"]),  # while collecting
            "updates_per_second": per_second(last, "updates", total["update_seconds"]),  # while updating
            "eval_share": round(total["eval_seconds"] / wall, 3) if wall else "",
            "elapsed_minutes": round(status["elapsed_minutes"], 2) if "elapsed_minutes" in status else "",
            "stopped_by_asha": stopped_at is not None,
            "stopped_at_minutes": round(stopped_at, 3) if stopped_at is not None else "",
            "outcome": outcome, "precision": last.get("precision", "") if last else "",
            "seed": study["seed"], "flags": shlex.join(trial_flags(study, trial))}


def choose_best(rows: list[dict]) -> dict | None:
    """The highest success at the last evaluation within the budget, among trials that ran to the
    budget (ASHA stopped the others earlier, at less time); ties go to the higher best success."""
    finished = [r for r in rows if r["outcome"] == "ran to the budget"]
    if not finished:
        return None
    return max(finished, key=lambda r: (float(r["final_success"]), float(r["best_success"])))


def best_text(study: dict, best: dict | None) -> str:
    head = f"Laptop-schedule study: {study['env']}, {study['agent']} agent, {study['minutes']:g} min per trial, seed {study['seed']}\n"
    if best is None:
        return head + "No trial ran to the budget with an evaluation in it: there is no winner.\n"
    schedule = schedule_flags(best)
    run = shlex.join(["python", "mhrl.py", *shlex.split(best["flags"]), "--minutes", f"{study['minutes']:g}",
                      "--epochs", "1000", "--log", "runs/laptop.csv", "--save", "runs/laptop.pt"])
    met = float(best["final_success"]) >= TARGET
    return (head +
            f"winner: {best['label']}\n"
            f"schedule: {shlex.join(schedule)}\n"
            f"measured in the study: success {float(best['final_success']):.3f} at the last evaluation within the "
            f"budget ({best['eval_episodes']} episodes, one seed) at {best['minutes']} min, {best['env_steps']} env "
            f"steps, {best['total_updates']} updates; target {TARGET} {'reached' if met else 'NOT reached'} in the study\n"
            f"\nre-run it, then measure it on 100 episodes:\n  {run}\n"
            f"  python mhrl.py --eval runs/laptop.pt --eval-episodes 100\n"
            f"\nthe study: {study['command']}\n")


def print_summary(study: dict, rows: list[dict], best: dict | None) -> None:
    print(f"\n{study['env']}, {study['agent']} agent: {len(rows)} trials of {study['minutes']:g} min "
          f"(ASHA milestones {', '.join(f'{m:g}' for m in study['asha']['rungs'])} min)")
    print(f"{'trial':<9} {'ep':>3} {'cyc':>4} {'upd':>4} {'batch':>5} {'eval':>4} {'vector':<6} "
          f"{'success':>7} {'min':>6} {'env steps':>9} {'updates':>7}  outcome")
    ranked = sorted(rows, key=lambda r: -float(r["final_success"]) if r["final_success"] != "" else 1.0)
    for r in ranked:
        success = f"{float(r['final_success']):.3f}" if r["final_success"] != "" else "-"
        print(f"{r['label']:<9} {r['episodes']:>3} {r['cycles']:>4} {r['updates']:>4} {r['batch_size']:>5} "
              f"{r['eval_episodes']:>4} {r['vector']:<6} {success:>7} {str(r['minutes']):>6} "
              f"{str(r['env_steps']):>9} {str(r['total_updates']):>7}  {r['outcome']}")
    print(f"winner: {best['label']} ({shlex.join(schedule_flags(best))})" if best else "winner: none")
    print(f"written: {os.path.join(study['out'], 'trials.csv')}, best.txt, search_space.json")


def plot_study(out: str) -> str:
    """<out>.png: every trial's success against wall-clock minutes (its log's rows within the
    budget), the winner drawn thick, trials ASHA stopped thin, the milestones dotted, the zero-action
    chance level of the env (results/stats.py) dashed. Returns the figure's path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import stats
    with open(os.path.join(out, "search_space.json")) as f:
        record = json.load(f)
    with open(os.path.join(out, "trials.csv"), newline="") as f:
        rows = {r["label"]: r for r in csv.DictReader(f)}
    winner = choose_best(list(rows.values()))
    budget = record["fixed"]["minutes"]
    figure, axis = plt.subplots(figsize=(11, 4.8))
    for trial in record["trials"]:
        log = [r for r in read_rows(os.path.join(out, "trials", trial["label"], "log.csv"))
               if float(r["wall_seconds"]) <= 60 * budget]
        if not log:
            continue
        minutes = [float(r["wall_seconds"]) / 60 for r in log]
        success = [float(r["success_rate"]) for r in log]
        best = winner is not None and trial["label"] == winner["label"]
        stopped = rows.get(trial["label"], {}).get("stopped_by_asha") == "True"
        label = (f"{trial['label']}: {trial['episodes']} ep, {trial['cycles']} cyc, {trial['updates']} upd, "
                 f"batch {trial['batch_size']}" + (" (winner)" if best else " (stopped)" if stopped else ""))
        axis.plot(minutes, success, marker="o", ms=3 if not best else 5, lw=3 if best else 0.8 if stopped else 1.6,
                  alpha=1 if best or not stopped else 0.6, label=label, zorder=3 if best else 2)
    for milestone in record["asha"]["rungs"]:
        axis.axvline(milestone, color="0.6", ls=":", lw=1)
    chance = stats.CHANCE.get(record["env"])
    if chance is not None:
        axis.axhline(chance, color="0.3", ls="--", lw=1, label=f"chance, zero action ({chance:g})")
    axis.set_xlim(0, budget * 1.02)
    axis.set_xlabel("wall-clock minutes of training (one torch thread, two trials side by side)")
    axis.set_ylabel("success rate (evaluation of the epoch)")
    axis.set_title(f"{record['env']}, {record['agent']} agent: schedules within {budget:g} min "
                   f"(ASHA milestones dotted)", fontsize=10)
    axis.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)  # beside the curves
    figure.tight_layout()
    path = out.rstrip("/") + ".png"
    figure.savefig(path, dpi=130)
    plt.close(figure)
    return path


# --- main ---------------------------------------------------------------------------------------------
def parse_args(argv: list[str] | None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     epilog=__doc__.split("\n\n")[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="FetchPush-v4", help="env id [FetchPush-v4]")
    parser.add_argument("--agent", choices=sorted(AGENTS), default="hier",
                        help="hier: --agent hier --worker small --reg 1; flat: --agent flat --worker small [hier]")
    parser.add_argument("--minutes", type=float, default=30.0, help="wall-clock budget of each trial [30]")
    parser.add_argument("--samples", type=int, default=12, help="trials, the reference schedules included [12]")
    parser.add_argument("--grace-minutes", type=float, default=None,
                        help="ASHA's first milestone: no trial is stopped before it [minutes / 6]")
    parser.add_argument("--reduction-factor", type=float, default=2.0,
                        help="ASHA: milestones grow by this factor; a trial below the 1 - 1/factor quantile stops [2]")
    parser.add_argument("--seed", type=int, default=0, help="mhrl.py --seed of every trial, and of the random draw [0]")
    parser.add_argument("--space", default=None,
                        help="JSON file {\"space\": {setting: [values]}, \"points\": [trials]} instead of the built-in "
                             "space and reference schedules (a study's search_space.json works)")
    parser.add_argument("--extra", default="",
                        help="further mhrl.py flags fixed for every trial, e.g. --extra='--hidden 16' (for tests; a real study "
                             "changes nothing but the schedule); no schedule, seed or file flags")
    parser.add_argument("--mhrl", default=MHRL, help="the mhrl.py to snapshot [the repository's]")
    parser.add_argument("--out", default=None,
                        help="study folder [results/studies/laptop_preset/tune_laptop/<env>_<agent>]")
    parser.add_argument("--runs-dir", default=None, help="trial checkpoints [~/mhrl-runs/tune_laptop/<out name>]")
    parser.add_argument("--address", default=None,
                        help="Ray cluster (host:port, 'auto'); default: a new local instance. Several nodes need "
                             "--out and --runs-dir on a folder every node mounts")
    parser.add_argument("--dry-run", action="store_true", help="print the trials and their commands; run nothing")
    parser.add_argument("--replot", metavar="FOLDER", default=None,
                        help="redraw the figure <FOLDER>.png of a finished study from its files; run nothing")
    args = parser.parse_args(argv)
    if args.minutes <= 0 or args.samples < 1:
        parser.error("--minutes must be > 0 and --samples at least 1")
    args.grace_minutes = args.grace_minutes or args.minutes / 6
    if not 0 < args.grace_minutes <= args.minutes or args.reduction_factor <= 1:
        parser.error("need 0 < --grace-minutes <= --minutes and --reduction-factor > 1")
    args.extra = shlex.split(args.extra)
    refused = [a.split("=")[0] for a in args.extra if a.split("=")[0] in NOT_EXTRA]
    if refused:
        parser.error(f"--extra may not set {refused[0]}: the study sets it")
    return args


def load_space(args) -> tuple[dict, list[dict]]:
    if not args.space:
        return SPACE, [AUTHORS] + ([PROJECT[family(args.env)]] if family(args.env) else [])
    with open(args.space) as f:
        given = json.load(f)
    space, points = given["space"], given.get("points", [])
    for name in [*space, *(k for p in points for k in p)]:
        if name not in SCHEDULE and name != "label":
            sys.exit(f"tune_laptop.py: error: '{name}' in {args.space} is not a schedule setting ({', '.join(SCHEDULE)})")
    missing = [k for k in SCHEDULE if k not in space]
    if missing:
        sys.exit(f"tune_laptop.py: error: {args.space} gives no values for {missing[0]}")
    return space, points


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.replot:
        print(f"written: {plot_study(os.path.abspath(args.replot))}")
        return 0
    space, references = load_space(args)
    trials = choose_trials(space, references, args.samples, args.seed)
    name = f"{args.env.split('-')[0].lower()}_{args.agent}"
    out = os.path.abspath(args.out or os.path.join(HERE, "tune_laptop", name))
    runs_dir = os.path.abspath(os.path.expanduser(args.runs_dir or os.path.join(
        "~", "mhrl-runs", "tune_laptop", os.path.basename(out))))
    command = shlex.join(["python", os.path.relpath(os.path.abspath(__file__), os.path.dirname(RESULTS)),
                          *(sys.argv[1:] if argv is None else argv)])
    study = {"env": args.env, "agent": args.agent, "minutes": args.minutes, "seed": args.seed, "extra": args.extra,
             "out": out, "runs_dir": runs_dir, "snapshot": os.path.join(runs_dir, "mhrl_snapshot.py"), "command": command,
             "asha": {"time_attr": "minutes", "metric": "success_rate", "mode": "max", "max_t": args.minutes,
                      "grace_period": args.grace_minutes, "reduction_factor": args.reduction_factor,
                      "rungs": [round(m, 6) for m in rungs(args.grace_minutes, args.minutes, args.reduction_factor)]}}
    if args.dry_run:
        print(f"{len(trials)} trials of {args.minutes:g} min, ASHA milestones "
              f"{', '.join(f'{m:g}' for m in study['asha']['rungs'])} min; --out {out}")
        for trial in trials:
            print(f"{trial['label']:<9} {shlex.join(trial_command(study, trial)[1:])}")
        return 0
    if os.path.exists(out) and os.listdir(out):
        print(f"tune_laptop.py: error: '{out}' already holds a study; choose another --out", file=sys.stderr)
        return 2
    old = [t["label"] + ".pt" for t in trials if os.path.exists(os.path.join(runs_dir, t["label"] + ".pt"))]
    if old:  # mhrl.py would refuse to --save over another run's checkpoint
        print(f"tune_laptop.py: error: '{runs_dir}' holds checkpoints of an earlier study ({old[0]}, ...); "
              "remove them or choose another --runs-dir", file=sys.stderr)
        return 2
    os.makedirs(out, exist_ok=True)
    os.makedirs(runs_dir, exist_ok=True)
    shutil.copyfile(args.mhrl, study["snapshot"])  # every trial runs this text, whatever happens to mhrl.py
    with open(study["snapshot"], "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()
    # A snapshot taken in the middle of an edit would fail every trial: find out now, not in an hour.
    check = subprocess.run([sys.executable, study["snapshot"], "--help"], capture_output=True, text=True,
                           timeout=300, cwd=runs_dir)
    if check.returncode != 0:
        print(f"tune_laptop.py: error: the snapshot of {args.mhrl} does not run: "
              f"{(check.stderr.strip().splitlines() or ['?'])[-1]}", file=sys.stderr)
        return 2

    sys.path.insert(0, os.path.dirname(RESULTS))
    import mhrl  # its write_csv writes trials.csv: imported now, so that an edit of mhrl.py during the study cannot fail it
    import ray
    from ray import tune
    from ray.tune.search.basic_variant import BasicVariantGenerator
    record = {"command": command, "env": args.env, "agent": args.agent, "agent_flags": AGENTS[args.agent],
              "fixed": {"seed": args.seed, "precision": "auto", "extra": args.extra, "minutes": args.minutes,
                        "epochs": 1000},
              "space": space, "trials": trials,
              "sampling": "the reference schedules first, then distinct random points of the grid "
                          f"(random.Random({args.seed}).shuffle)",
              "asha": study["asha"], "resources_per_trial": "CPU = --threads",
              "mhrl_snapshot_sha256": digest, "ray": ray.__version__}
    with open(os.path.join(out, "search_space.json"), "w") as f:
        json.dump(record, f, indent=1)

    scheduler = make_scheduler(study)
    trainable = tune.with_resources(tune.with_parameters(make_trainable(), study=study),
                                    lambda config: tune.PlacementGroupFactory([{"CPU": config["threads"]}]))
    param_space = {"label": tune.choice([t["label"] for t in trials]),
                   **{k: tune.choice(v) for k, v in space.items()}}
    # A new local instance unless told otherwise ('local'); --address auto joins one started by `ray start`.
    address = args.address or "local"
    ray.init(address=address, **({} if address.startswith("ray://") else {"include_dashboard": False}))
    try:
        tuner = tune.Tuner(
            trainable, param_space=param_space,
            tune_config=tune.TuneConfig(metric="success_rate", mode="max", scheduler=scheduler,
                                        search_alg=BasicVariantGenerator(points_to_evaluate=trials),
                                        num_samples=len(trials)),
            # No Tune checkpoints (a class trainable gets one at its end by default): a trial's state is
            # its mhrl.py checkpoint, and a stopped trial is not resumed.
            run_config=tune.RunConfig(name="ray_tune", storage_path=runs_dir, verbose=1,
                                      checkpoint_config=tune.CheckpointConfig(checkpoint_at_end=False)))
        try:
            results = tuner.fit()
            errors = {r.config["label"]: str(r.error) for r in results if r.error is not None and r.config}
        except KeyboardInterrupt:  # Tune has stopped the trials; write down what they measured
            errors = {}
    finally:
        ray.shutdown()

    rows = [summarise_trial(study, t, scheduler.stopped.get(t["label"]), errors.get(t["label"], ""))
            for t in trials]
    mhrl.write_csv(os.path.join(out, "trials.csv"), rows)
    best = choose_best(rows)
    with open(os.path.join(out, "best.txt"), "w") as f:
        f.write(best_text(study, best))
    print_summary(study, rows, best)
    try:  # the study's files are written; a figure that fails must not lose them
        print(f"figure: {plot_study(out)}")
    except Exception as error:  # noqa: BLE001
        print(f"tune_laptop.py: no figure ({type(error).__name__}: {error}); redraw with --replot {out}", file=sys.stderr)
    return 0 if best else 1


if __name__ == "__main__":
    sys.exit(main())
