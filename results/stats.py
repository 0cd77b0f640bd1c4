"""The statistics of results/README.md, from the committed CSV logs, with rliable (Agarwal et al., 2021).

    python results/stats.py                  # per Fig. 3 task: per-seed detail, the planner; the claims table
    python results/stats.py --last-epochs 1  # the same with each run's final evaluation alone

Score of a run: its mean success rate over its last LAST_EPOCHS evaluations (the last epochs every
seed of the method reached). Aggregate over seeds: the interquartile mean (rliable's
`aggregate_iqm`), with a 95% stratified-bootstrap interval over seeds (rliable's
`get_interval_estimates`, percentile method); and, for a pair of methods, the probability of
improvement P(X > Y) with its own 95% interval (`probability_of_improvement`). Each bootstrap is
seeded by what it is of (the task, the methods, the score: `comparison_seed`), so one comparison has
one interval in every script and whatever was computed before it.

Verdicts: the rule stated in results/README.md ("How to read a verdict"), implemented by `verdict`.

Provenance (results/README.md, "Provenance"): every comparison, and every aggregate over runs, takes
runs of one code only, by `code_class`: their logs' code_sha256 values must be one hash or hashes that
results/equivalences.txt lists as computing the same numbers. Otherwise the verdict is "refused",
naming two hashes. Logs older than the code_sha256 column are a class of their own, "unrecorded":
their comparisons are computed and marked †.
"""
from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import glob
import hashlib
import os
import re
import signal
import sys

import numpy as np
import scipy.stats

from rliable import library as rly
from rliable import metrics

from jobs import Job, finished_log, results_jobs  # results/jobs.py

RESULTS = os.path.dirname(os.path.abspath(__file__))
LAST_EPOCHS = 3     # 3 evaluations of 20 episodes each: 60 episodes per run instead of 20
REPS = 2000         # bootstrap resamples; with 3 seeds the 95% interval of the IQM is [worst, best] seed anyway
TOLERANCE = 1e-9    # equal scores (means of multiples of 1/20) may differ in the last float bit
SEEDS_FOR_A_VERDICT = 3  # finished seeds each side of a comparison needs; until then it is "pending"

# Zero-action success rates over 200 episodes: `python results/studies/chance/chance.py FetchPush-v4
# FetchPickAndPlace-v4 FetchSlide-v4 HandManipulateEggRotate-v1 PointMaze_Medium_Diverse_GR-v3
# PointMaze_Medium_Diverse_GDense-v3`.
CHANCE = {"FetchPush-v4": 0.055, "FetchPickAndPlace-v4": 0.025, "FetchSlide-v4": 0.0,
          "HandManipulateEggRotate-v1": 0.0, "PointMaze_Medium_Diverse_GR-v3": 0.0,
          "PointMaze_Medium_Diverse_GDense-v3": 0.0}

# Method folder -> name in tables and legends, in the order they are shown.
LABELS = {
    "flat": "Flat",
    "flat_capable": "Flat, capable worker",
    "hier_reg0": "Hierarchy (λ=0)",
    "hier_reg1": "Hierarchy + Reg. (λ=1)",
    "hier_concat": "Hierarchy (λ=1), concat critic",
    "flat_concat": "Flat, concat critic",
    "hops1": "Hierarchy (λ=1), 1 hop",
    "hops4": "Hierarchy (λ=1), 4 hops",
    "hier_capable": "Hierarchy (λ=1), capable worker",
    "hier_quadrants_reg0": "Quadrants (λ=0)",
    "hier_quadrants_reg1": "Quadrants (λ=1)",
    "hiro_capable": "HIRO, capable worker",
    "hiro_small": "HIRO, small worker",
    "hiro_freeze_capable": "HIRO + Freeze, capable worker",
    "hiro_freeze_small": "HIRO + Freeze, small worker",
}


# --- Logs ----------------------------------------------------------------------------------------
# Columns of mhrl.py's log that are text even when they look like numbers (a hash of digits only).
TEXT_COLUMNS = {"precision", "preset", "code_sha256", "code_commit", "torch_version", "cpu_amx", "mhrl_sha256"}


def read_log(path: str) -> dict[str, np.ndarray]:
    """One CSV log of mhrl.py: column -> array over epochs. Numbers become floats, an empty entry NaN
    (success_rate_flat_acting between the epochs it runs at; every diagnostic of a flat run); text
    columns stay text."""
    with open(path) as file:
        rows = list(csv.DictReader(file))
    columns = {}
    for key in rows[0] if rows else []:
        values = [r[key] for r in rows]
        if key not in TEXT_COLUMNS:
            try:
                columns[key] = np.array([float(v) if v != "" else np.nan for v in values])
                continue
            except ValueError:
                pass
        columns[key] = np.array(values)
    return columns


def method_logs(folder: str) -> dict[str, list[dict[str, np.ndarray]]]:
    """Experiment folder -> {method: [log of each finished seed]}, methods in LABELS order. A log
    its job has not finished (a study still running, or stopped to be resumed) is left out."""
    logs = {}
    for method in os.listdir(folder) if os.path.isdir(folder) else []:  # a study not started has no folder
        paths = [p for p in sorted(glob.glob(os.path.join(folder, method, "seed*.csv"))) if finished_log(p)]
        if paths:
            logs[method] = [read_log(p) for p in paths]
    return dict(sorted(logs.items(), key=lambda item: (list(LABELS).index(item[0]) if item[0] in LABELS
                                                        else len(LABELS), item[0])))


def method_seeds(folder: str, method: str) -> list[int]:
    """The seeds of method_logs(folder)[method], in its order (from the logs' names, seed<N>.csv)."""
    paths = [p for p in sorted(glob.glob(os.path.join(folder, method, "seed*.csv"))) if finished_log(p)]
    return [int(os.path.basename(p)[4:-4]) for p in paths]


def experiment_logs(folder: str) -> dict[str, list[dict[str, np.ndarray]]]:
    """method_logs with every run cut to the epochs that every run of the experiment reached, so that
    all methods are scored at the same env steps (a Fig. 3 pilot ran longer than the seeds after it)."""
    logs = method_logs(folder)
    if not logs:
        return {}
    length = min(common_length(runs) for runs in logs.values())
    return {m: [{k: v[:length] for k, v in run.items()} for run in runs] for m, runs in logs.items()}


# --- Provenance: which code made a run -----------------------------------------------------------
EQUIVALENCES = os.path.join(RESULTS, "equivalences.txt")
UNRECORDED = "unrecorded"  # the code of a log (or of rows) older than the code_sha256 column
UNRECORDED_MARK = " †"
UNRECORDED_NOTE = ("† Logs older than the provenance column: which code made them is not recorded "
                   "(results/README.md, \"Provenance\").")


class DifferentCode(Exception):
    """Runs of two codes that no listed equivalence joins: stats.py neither compares nor pools them."""
    def __init__(self, code_a: str, code_b: str):
        super().__init__(f"refused: runs of different code ({code_a} vs {code_b})")


def read_equivalences(path: str = EQUIVALENCES) -> dict[str, str]:
    """Hash -> a representative of its class of equivalent code. Each line of the file lists two hashes
    (code_sha256, 12 hex digits) and the command whose output shows that they compute the same
    numbers; equivalence is transitive (union-find over the listed pairs). `#` starts a comment line."""
    parent: dict[str, str] = {}

    def root(code: str) -> str:
        while parent.setdefault(code, code) != code:
            code = parent[code]
        return code
    with open(path) as file:
        for number, line in enumerate(file, 1):
            words = line.split()
            if not words or words[0].startswith("#"):
                continue
            if len(words) < 3 or not all(re.fullmatch("[0-9a-f]{12}", code) for code in words[:2]):
                raise SystemExit(f"{path}:{number}: an equivalence is two 12-digit code_sha256 hashes "
                                 "and the command whose output shows it")
            parent[root(words[0])] = root(words[1])
    return {code: root(code) for code in parent}


def run_code(run: dict[str, np.ndarray]) -> set[str]:
    """The code_sha256 values of a run's rows (a run resumed under another mhrl.py has several);
    UNRECORDED for a log, or rows, older than the column."""
    return {code or UNRECORDED for code in run.get("code_sha256", [UNRECORDED])}


def code_class(runs: list[dict[str, np.ndarray]], equivalences: str = EQUIVALENCES) -> str:
    """The one class of code that made every row of these runs: a representative hash, or UNRECORDED
    (logs older than the provenance column are a class of their own). Raises DifferentCode, naming
    a hash of each of two classes, when the runs' code lies in more than one."""
    classes = read_equivalences(equivalences)
    found = {}  # class -> the first hash of it among the runs
    for code in sorted(set().union(*map(run_code, runs))):
        found.setdefault(classes.get(code, code), code)
    if len(found) > 1:
        raise DifferentCode(*list(found.values())[:2])
    return next(iter(found))


def on_mhrl(run: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The run as far as mhrl.py goes: a baseline's rows (results/baselines/hiro.py) name the mhrl.py
    whose episodes and evaluation they ran in `mhrl_sha256`, beside their own code in `code_sha256`."""
    return {"code_sha256": run["mhrl_sha256"]} if "mhrl_sha256" in run else run


def mark(runs: list[dict[str, np.ndarray]], equivalences: str = EQUIVALENCES) -> str:
    """The mark of a comparison or aggregate over these runs: UNRECORDED_MARK for logs older than the
    provenance column, nothing for runs of one recorded code; raises DifferentCode as code_class does.
    A baseline's runs must be of one code among themselves, and every run of one mhrl.py."""
    baseline = [run for run in runs if "mhrl_sha256" in run]
    if baseline:
        code_class(baseline, equivalences)
        code_class([on_mhrl(run) for run in runs], equivalences)
        return ""
    return UNRECORDED_MARK if code_class(runs, equivalences) == UNRECORDED else ""


def with_note(table: list[str]) -> list[str]:
    """A table and, if a row carries UNRECORDED_MARK, the note that says what it means."""
    return table + ["", UNRECORDED_NOTE] if any(UNRECORDED_MARK in row for row in table) else table


def label(method: str) -> str:
    return LABELS.get(method, method)


def experiment_jobs(folder: str) -> dict[str, Job]:
    """The jobs (of the jobs files under results/) whose logs make up an experiment, by log path: those
    that write into its method folders, <folder>/<method>/seed<k>.csv."""
    folder = os.path.realpath(folder)
    return {log: job for log, job in results_jobs().items() if os.path.dirname(os.path.dirname(log)) == folder}


def progress(folder: str) -> tuple[int, int]:
    """(finished, planned) runs of an experiment."""
    logs = experiment_jobs(folder)
    return sum(finished_log(log) for log in logs), len(logs)


def job_flags(folder: str) -> list[str]:
    """The mhrl.py flags of an experiment's first job (their --env and --eval-episodes are every run's)."""
    return next(iter(experiment_jobs(folder).values())).flags


def flag(folder: str, name: str) -> str:
    flags = job_flags(folder)
    return flags[flags.index(name) + 1]


def env_of(folder: str) -> str:
    return flag(folder, "--env")


# --- Scores and intervals ------------------------------------------------------------------------
def common_length(runs: list[dict[str, np.ndarray]]) -> int:
    return min(len(run["success_rate"]) for run in runs)


def final_scores(runs: list[dict[str, np.ndarray]], column: str = "success_rate") -> np.ndarray:
    """Per run: mean of `column` over the last LAST_EPOCHS epochs every run reached, skipping the
    epochs where it is empty (success_rate_flat_acting runs every --flat-acting-every epochs). (runs,)"""
    length = common_length(runs)
    window = [run[column][max(0, length - LAST_EPOCHS):length] for run in runs]
    return np.array([w[np.isfinite(w)].mean() if np.isfinite(w).any() else np.nan for w in window])


def planner_excess(runs: list[dict[str, np.ndarray]]) -> np.ndarray:
    """Per run: worker_loss - planner_loss (about J - Q of the direct path, Eq. 9) over the last epochs."""
    return final_scores(runs, "worker_loss") - final_scores(runs, "planner_loss")


SCORES = {"final": final_scores}


def comparison_seed(*names: str) -> int:
    """The seed of the bootstrap of one comparison or aggregate, from the names of what it is of (e.g.
    "fig3/fetchpush", "hier_reg0", "flat", "final"): the first 4 bytes of their sha256, not Python's
    hash(), which is salted per process. The same names give the same seed in every script and run."""
    return int.from_bytes(hashlib.sha256("\x1f".join(names).encode()).digest()[:4], "little")


@contextlib.contextmanager
def seeded_resampling(*names: str):
    """rliable's bootstraps draw their indices from numpy's global generator (np.random.choice) and
    ignore a random_state: the generator is seeded with comparison_seed(*names) for the block and
    restored after it, so that an interval depends on its scores and names only, not on the
    intervals computed before it."""
    outside = np.random.get_state()
    np.random.seed(comparison_seed(*names))
    try:
        yield
    finally:
        np.random.set_state(outside)


def bootstrap(score_dict: dict, func, *names: str) -> tuple[dict, dict]:
    """rliable's get_interval_estimates (95%, percentile method) with REPS resamples, each key of
    score_dict resampled alone under the seed of (*names, key): a key's interval does not depend on
    the other keys, nor on their order."""
    points, intervals = {}, {}
    for key, scores in score_dict.items():
        with seeded_resampling(*names, key):
            point, interval = rly.get_interval_estimates({key: scores}, func, reps=REPS)
        points[key], intervals[key] = point[key], interval[key]
    return points, intervals


def iqm_interval(scores: np.ndarray, *names: str) -> tuple[float, float, float]:
    """IQM over runs of one score per run, and its 95% stratified-bootstrap interval: (iqm, low, high).
    names: what the scores are of (experiment, method, score), which seed the bootstrap."""
    point, interval = bootstrap({"iqm": scores.reshape(-1, 1)},  # (runs, 1 task)
                                lambda s: np.array([metrics.aggregate_iqm(s)]), *names)
    return float(point["iqm"][0]), float(interval["iqm"][0, 0]), float(interval["iqm"][1, 0])


def iqm_curve(curves: np.ndarray, *names: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-epoch IQM over runs of curves (runs, epochs) and its 95% bootstrap band: (iqm, low, high)."""
    def iqm_per_epoch(s):  # s: (runs, 1 task, epochs); the same trimmed mean as aggregate_iqm, per epoch
        return scipy.stats.trim_mean(s.reshape(-1, s.shape[-1]), proportiontocut=0.25, axis=0)
    point, interval = bootstrap({"curve": curves[:, None, :]}, iqm_per_epoch, *names)
    return point["curve"], interval["curve"][0], interval["curve"][1]


def curve_mark(runs: list[dict[str, np.ndarray]], equivalences: str, where: str) -> str | None:
    """mark(runs) for a curve's legend, or None, the refusal said on stderr: such runs get no curve."""
    try:
        return mark(runs, equivalences)
    except DifferentCode as refusal:
        print(f"{where}: {refusal}", file=sys.stderr)
        return None


def draw_iqm_curve(axes_and_x: list, success: np.ndarray, colour, label: str, marked: str, *names: str) -> None:
    """On each (axis, x) the per-epoch IQM of success (runs, epochs), its band, and a legend entry
    'label (N seeds)' with the runs' mark. names: what the runs are (experiment, method), which seed
    the bootstrap."""
    iqm, low, high = iqm_curve(success, *names)
    label = f"{label} ({len(success)} seed{'s' * (len(success) != 1)}){marked}"
    for axis, x in axes_and_x:
        axis.plot(x, iqm, color=colour, marker="o", ms=2.5, label=label)
        axis.fill_between(x, low, high, color=colour, alpha=0.15, lw=0)


def improvement_probability(x: np.ndarray, y: np.ndarray, *names: str) -> tuple[float, float, float]:
    """P(X > Y) of rliable (Mann-Whitney over runs, ties count half) and its 95% interval: (p, low, high).
    names: what X and Y are (experiment, method X, method Y, score), which seed the bootstrap."""
    point, interval = bootstrap({"x>y": [x.reshape(-1, 1), y.reshape(-1, 1)]},
                                lambda a, b: np.array([metrics.probability_of_improvement(a, b)]), *names)
    return float(point["x>y"][0]), float(interval["x>y"][0, 0]), float(interval["x>y"][1, 0])


def verdict(relation: str, x: tuple[float, float], y: tuple[float, float]) -> str:
    """The one rule of results/README.md, on two 95% intervals (low, high) for a claim "X > Y" or "X = Y"."""
    x_above, y_above = x[0] > y[1] + TOLERANCE, y[0] > x[1] + TOLERANCE
    if relation == ">":
        return "holds" if x_above else "does not hold" if y_above else "inconclusive"
    if relation == "=":
        return "does not hold" if x_above or y_above else "inconclusive"
    raise ValueError(relation)


# --- The paper's claims, each as comparisons of two methods on one score ---------------------------
@dataclasses.dataclass
class Comparison:
    experiment: str   # folder under results/
    x: str            # method folder, "chance", or "<other experiment>:<method>" (e.g. Figure 3's λ=1)
    relation: str     # ">" or "="
    y: str
    score: str = "final"


@dataclasses.dataclass
class Claim:
    text: str
    comparisons: list[Comparison]


# Figure 3's five tasks, in the paper's order (results/fig3.py's TASKS): the runs of results/fig3/jobs.txt.
# A comparison whose methods have fewer than three finished seeds is pending.
FIG3 = ["fig3/pickandplace", "fig3/slide", "fig3/fetchpush", "fig3/eggrotate", "fig3/pointmaze"]
CLAIMS = [
    Claim("With a resource-constrained worker, the flat baseline consistently underperforms both "
          "hierarchical variants (Sec. 5.3.1, Fig. 3)",
          [Comparison(e, h, ">", "flat") for e in FIG3 for h in ["hier_reg0", "hier_reg1"]]),
    Claim("... and the hierarchical variants learn effectively (Sec. 5.3.1): above chance",
          [Comparison(e, h, ">", "chance") for e in FIG3 for h in ["hier_reg0", "hier_reg1"]]),
    Claim("Trajectory regularisation tends to help the hierarchy, most noticeably on PointMaze (Sec. 5.3.1)",
          [Comparison(e, "hier_reg1", ">", "hier_reg0") for e in FIG3]),
    Claim("Without MRN's metric (a concat critic) the hierarchy collapses, while the flat agent still learns "
          "(App. F, Fig. 13)",
          [Comparison("fig13", "fig3/fetchpush:hier_reg1", ">", "hier_concat"),
           Comparison("fig13", "flat_concat", ">", "chance")]),
    Claim("... though it is \"generally less sample-efficient\" than the flat agent with MRN and \"often reaches "
          "lower final performance\" (App. F, Fig. 13)",
          [Comparison("fig13", "fig3/fetchpush:flat", ">", "flat_concat")]),
    Claim("On FetchPush the number of hops makes no significant difference (App. A.3, Fig. 8)",
          [Comparison("fig8", h, "=", "fig3/fetchpush:hier_reg1") for h in ["hops1", "hops4"]]),
    Claim("With the capable worker the hierarchy is competitive with the flat agent (Sec. 5.3.2, Fig. 4)",
          [Comparison("fig4", "hier_capable", "=", "flat_capable")]),
    Claim("Four small quadrant workers match the capable flat agent at λ=0, and with regularisation (λ=1) "
          "\"performed even better\" (Sec. 5.4, Fig. 5)",
          [Comparison("fig5", "hier_quadrants_reg0", "=", "flat_capable"),
           Comparison("fig5", "hier_quadrants_reg1", ">", "flat_capable"),
           Comparison("fig5", "hier_quadrants_reg1", ">", "hier_quadrants_reg0")]),
    Claim("HIRO's resource-constrained worker fails where its capable worker learns (App. B, Fig. 10; "
          "dense reward, PointMaze instead of AntMaze)",
          [Comparison("fig10", "hiro_capable", ">", "hiro_small")]),
    Claim("Freezing HIRO's pre-trained low level does not rescue the small worker, nor help the capable one "
          "(App. D, Fig. 11); tested as capable > small, and HIRO + Freeze > HIRO, which the paper expects "
          "not to hold",
          [Comparison("fig11", "hiro_freeze_capable", ">", "hiro_freeze_small"),
           Comparison("fig11", "hiro_freeze_capable", ">", "fig10:hiro_capable"),
           Comparison("fig11", "hiro_freeze_small", ">", "fig10:hiro_small")]),
    Claim("Under the shared sparse reward, with capable workers, the method beats HIRO and HIRO + Freeze "
          "(App. E, Fig. 12)",
          [Comparison("fig12/fetchpush", "fig4:hier_capable", ">", h) for h in ["hiro_capable", "hiro_freeze_capable"]]
          + [Comparison("fig12/pointmaze", "hier_capable", ">", h) for h in ["hiro_capable", "hiro_freeze_capable"]]),
]


def where(experiment: str, method: str) -> tuple[str, str]:
    """(experiment, method) of one side: "fig3/fetchpush:hier_reg1" names another experiment's method."""
    return tuple(method.split(":", 1)) if ":" in method else (experiment, method)


def side_label(experiment: str, method: str) -> str:
    other, name = where(experiment, method)
    return label(name) + (f" (`{other}`)" if other != experiment else "")


def side_runs(experiment: str, method: str) -> list[dict[str, np.ndarray]]:
    other, name = where(experiment, method)
    return experiment_logs(os.path.join(RESULTS, other)).get(name, [])


def side(experiment: str, method: str, score: str) -> tuple[str, np.ndarray | None, tuple[float, float, float]]:
    """(name, per-run scores or None for chance, (iqm, low, high)) of one side of a comparison. A
    method of another experiment keeps that experiment's names for its bootstrap, so its interval
    is the one that experiment's own tables give."""
    folder = os.path.join(RESULTS, experiment)
    if method == "chance":
        level = CHANCE[env_of(folder)]
        return f"chance ({level:g})", None, (level, level, level)
    other, name = where(experiment, method)
    scores = SCORES[score](side_runs(experiment, method))
    return side_label(experiment, method), scores, iqm_interval(scores, other, name, score)


def budget(experiment: str) -> str:
    """'FetchPush, 600k steps (`fig3/fetchpush`)': the env, the env steps at which an experiment's runs
    are scored, and the folder of its logs (two experiments may share an env and a budget)."""
    folder = os.path.join(RESULTS, experiment)
    env = env_of(folder).split("-v")[0].split("_")[0]  # 'FetchPush-v4' -> 'FetchPush', 'PointMaze_Medium...' -> 'PointMaze'
    logs = experiment_logs(folder)
    if not logs:
        return f"{env} (`{experiment}`)"
    runs = next(iter(logs.values()))
    return f"{env}, {int(runs[0]['env_steps'][-1]) // 1000}k steps (`{experiment}`)"


def paired_differences(experiment: str, x: str, y: str, x_scores: np.ndarray, y_scores: np.ndarray | None) -> str:
    """X - Y seed by seed, for the seeds both have: runs of one seed are evaluated on the same
    episodes (the evaluation's env seeds come from --seed), so a seed that fails in every method
    shows as a difference near 0, not as a gap. '—' against chance."""
    if y_scores is None:
        return "—"
    x_by_seed = dict(zip(method_seeds(os.path.join(RESULTS, where(experiment, x)[0]), where(experiment, x)[1]), x_scores))
    y_by_seed = dict(zip(method_seeds(os.path.join(RESULTS, where(experiment, y)[0]), where(experiment, y)[1]), y_scores))
    return ", ".join(f"{s}: {x_by_seed[s] - y_by_seed[s]:+.2f}" for s in sorted(x_by_seed.keys() & y_by_seed.keys()))


def fmt(point: float, low: float, high: float) -> str:
    return f"{point:.3f} [{low:.3f}, {high:.3f}]"


def claims_table(equivalences: str = EQUIVALENCES, experiments: set[str] | None = None) -> list[str]:
    """The claims table; with `experiments`, only the comparisons made in those folders."""
    lines = ["| claim (paper) | comparison (score) | X: IQM [95% CI] | Y: IQM [95% CI] | X − Y per seed "
             "| P(X > Y) [95% CI] | verdict |", "|---|---|---|---|---|---|---|"]
    for claim in CLAIMS:
        kept = [c for c in claim.comparisons if experiments is None or c.experiment in experiments]
        for i, c in enumerate(kept):
            logs = {m: side_runs(c.experiment, m) for m in (c.x, c.y) if m != "chance"}
            names = [side(c.experiment, m, c.score)[0] if m == "chance" else side_label(c.experiment, m)
                     for m in (c.x, c.y)]
            row = f"| {claim.text if i == 0 else '〃'} | {budget(c.experiment)}: {names[0]} {c.relation} {names[1]} ({c.score}) |"
            seeds = {m: len(logs.get(m, [])) for m in {c.x, c.y} - {"chance"}}
            if min(seeds.values()) < SEEDS_FOR_A_VERDICT:  # a study still running: no interval yet
                have = [names[k] if m == "chance" else
                        f"{side_label(c.experiment, m)}: {seeds[m]} seed{'s' * (seeds[m] != 1)} finished"
                        + (f" (a verdict needs {SEEDS_FOR_A_VERDICT})" if seeds[m] < SEEDS_FOR_A_VERDICT else "")
                        for k, m in enumerate((c.x, c.y))]
                lines.append(f"{row} {have[0]} | {have[1]} | — | — | **pending** |")
                continue
            try:
                marked = mark([run for m in seeds for run in logs[m]], equivalences)
            except DifferentCode as refusal:
                lines.append(f"{row} — | — | — | — | **{refusal}** |")
                continue
            _, x_scores, x = side(c.experiment, c.x, c.score)
            _, y_scores, y = side(c.experiment, c.y, c.score)
            p = (fmt(*improvement_probability(x_scores, y_scores, c.experiment, c.x, c.y, c.score))
                 if y_scores is not None else "—")
            paired = paired_differences(c.experiment, c.x, c.y, x_scores, y_scores)
            lines.append(f"{row} {fmt(*x)} | {fmt(*y)} | {paired} | {p} | **{verdict(c.relation, x[1:], y[1:])}**{marked} |")
    return with_note(lines)


# --- Per-experiment tables and per-seed details --------------------------------------------------
def experiment_name(folder: str) -> str:
    """An experiment folder as its comparisons name it: its path under results/, e.g. 'fig3/fetchpush'."""
    return os.path.relpath(os.path.realpath(folder), os.path.realpath(RESULTS)).replace(os.sep, "/")


def experiment_table(folder: str, equivalences: str = EQUIVALENCES) -> list[str]:
    lines = [f"| method | seeds | env steps | updates | wall minutes per run | final success per seed "
             f"(last {LAST_EPOCHS} epochs) | IQM [95% CI] |", "|---|---|---|---|---|---|---|"]
    for method, runs in experiment_logs(folder).items():
        length = common_length(runs)
        scores = final_scores(runs)
        # a baseline's log (hiro.py) times its epochs but keeps no running clock or update count
        minutes = np.mean([run["wall_seconds"][length - 1] if "wall_seconds" in run
                           else run["epoch_seconds"][:length].sum() for run in runs]) / 60
        updates = f"{int(runs[0]['updates'][length - 1]):,}" if "updates" in runs[0] else "—"
        try:
            aggregate = interval_or_pending(scores, experiment_name(folder), method, "final") + mark(runs, equivalences)
        except DifferentCode as refusal:
            aggregate = str(refusal)
        lines.append(f"| {label(method)} (`{method}`) | {len(runs)} | {int(runs[0]['env_steps'][length - 1]):,} | "
                     f"{updates} | {minutes:.1f} | "
                     f"{', '.join(f'{s:.3f}' for s in scores)} | {aggregate} |")
    return with_note(lines)


def interval_or_pending(scores: np.ndarray, *names: str) -> str:
    if len(scores) < SEEDS_FOR_A_VERDICT:
        return f"pending ({len(scores)} of {SEEDS_FOR_A_VERDICT} seeds)"
    return fmt(*iqm_interval(scores, *names))


def experiment_details(folder: str) -> list[str]:
    """Per seed: first epoch with any success, evaluations with any success, the planner's excess, the
    precision of the matrix products and the code that made it."""
    lines = []
    for method, runs in experiment_logs(folder).items():
        first = [str(int(np.argmax(run["success_rate"] > 0)) + 1) if (run["success_rate"] > 0).any() else "none"
                 for run in runs]
        any_success = [str(int((run["success_rate"] > 0).sum())) for run in runs]
        text = (f"- {label(method)}: first epoch with any success {', '.join(first)}; "
                f"epochs with any success {', '.join(any_success)} of {common_length(runs)}")
        if "planner_loss" in runs[0] and np.isfinite(runs[0]["planner_loss"]).all():
            excess = ", ".join(f"{e:+.3f}" for e in planner_excess(runs))
            planner = ", ".join(f"{v:.2f}" for v in final_scores(runs, "planner_loss"))
            text += f"; worker_loss − planner_loss over the last {LAST_EPOCHS} epochs {excess} (planner_loss {planner})"
        if "precision" in runs[0]:  # logs since --precision existed; a run keeps one precision throughout
            text += f"; precision {', '.join('/'.join(sorted(set(run['precision']))) for run in runs)}"
        if any("code_sha256" in run for run in runs):  # logs since the provenance column
            text += f"; code {', '.join('/'.join(sorted(run_code(run))) for run in runs)}"
        lines.append(text)
    return lines


PLANNER_COLUMNS = ["success_rate_flat_acting", "bound_gap", "subgoal_to_goal", "subgoal_to_achieved"]


def planner_table(folder: str, equivalences: str = EQUIVALENCES) -> list[str]:
    """What the planner does, for hierarchical runs that log its diagnostics (runs from 2026-12-14 on):
    success with the planner against the same agent acting flat on the same evaluation episodes, the
    gap of Eq. (9), the action penalty (the part of worker_loss that is not -Q), and where the decoded
    subgoal lies; each over the scoring epochs, per seed."""
    lines = []
    for method, runs in experiment_logs(folder).items():
        # Flat runs leave these columns empty (NaN); older hierarchical runs lack them.
        if not all(c in run and np.isfinite(final_scores([run], c)).all() for run in runs for c in PLANNER_COLUMNS):
            continue
        planned, flat_acting = final_scores(runs), final_scores(runs, "success_rate_flat_acting")
        per_seed = {c: ", ".join(f"{v:.3f}" for v in final_scores(runs, c))
                    for c in PLANNER_COLUMNS + ["action_penalty"]}
        names = (experiment_name(folder), method, "final")
        acting_names = (experiment_name(folder), method, "final, acting flat")
        try:
            marked = mark(runs, equivalences)
            rule = (verdict(">", iqm_interval(planned, *names)[1:], iqm_interval(flat_acting, *acting_names)[1:])
                    if len(runs) >= SEEDS_FOR_A_VERDICT else "pending")
            pooled = [interval_or_pending(planned, *names), interval_or_pending(flat_acting, *acting_names),
                      rule + marked]
        except DifferentCode as refusal:
            pooled = ["—", "—", str(refusal)]
        lowest_gap = ", ".join(f"{run['bound_gap'].min():.4f}" for run in runs)  # Eq. (9): never below 0
        lines.append(f"| {label(method)} | {' | '.join(pooled)} | "
                     f"{per_seed['bound_gap']} | {lowest_gap} | {per_seed['action_penalty']} | "
                     f"{per_seed['subgoal_to_goal']} | {per_seed['subgoal_to_achieved']} |")
    if not lines:
        return []
    return ["| method | success, acting with the planner: IQM [95% CI] | success, the same agent acting flat "
            "(a = π_ll(s, g)): IQM [95% CI] | planner > acting flat | bound_gap per seed | "
            "lowest bound_gap at any epoch | action_penalty per seed | subgoal to goal per seed | "
            "subgoal to achieved per seed |",
            "|---|---|---|---|---|---|---|---|---|"] + with_note(lines)


def main() -> None:
    global LAST_EPOCHS
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--last-epochs", type=int, default=LAST_EPOCHS,
                        help=f"epochs at the end of each run that its final score averages [{LAST_EPOCHS}]")
    parser.add_argument("--equivalences", default=EQUIVALENCES,
                        help="the file of hashes of code that computes the same numbers [results/equivalences.txt]")
    args = parser.parse_args()
    LAST_EPOCHS = args.last_epochs
    for experiment in FIG3:
        folder = os.path.join(RESULTS, experiment)
        print(f"## {experiment} ({env_of(folder)}, chance {CHANCE[env_of(folder)]:g})\n")
        done, planned = progress(folder)
        if done < planned:
            print(f"Still running: {done} of its {planned} runs have finished; only those are scored.\n")
        if not done:
            continue
        print("\n".join(experiment_table(folder, args.equivalences)) + "\n")
        print("\n".join(experiment_details(folder)) + "\n")
        planner = planner_table(folder, args.equivalences)
        if planner:
            print(f"What the planner does (last {LAST_EPOCHS} scored epochs):\n")
            print("\n".join(planner) + "\n")
    print(f"## The claims (bootstrap: {REPS} resamples, each seeded by its comparison)\n")
    print("\n".join(claims_table(args.equivalences)))


if __name__ == "__main__":
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `| head` ends it quietly, as it ends Unix tools
    main()
