"""The numbers of results/README.md, from the committed CSV logs, with rliable (Agarwal et al., 2021).

    python results/stats.py                  # every table, per-seed detail and verdict of results/README.md
    python results/stats.py --last-epochs 1  # the same with each run's final evaluation alone

Score of a run: its mean success rate over its last LAST_EPOCHS evaluations (the last epochs every
seed of the method reached). Aggregate over seeds: the interquartile mean (rliable's
`aggregate_iqm`), with a 95% stratified-bootstrap interval over seeds (rliable's
`get_interval_estimates`, percentile method); and, for a pair of methods, the probability of
improvement P(X > Y) with its own 95% interval (`probability_of_improvement`).

Verdicts: the rule stated in results/README.md ("The verdict rule"), implemented by `verdict`.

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
import os
import re
import signal

import numpy as np
import scipy.stats

from rliable import library as rly
from rliable import metrics

from jobs import Job, finished_log, results_jobs  # results/jobs.py

RESULTS = os.path.dirname(os.path.abspath(__file__))
LAST_EPOCHS = 3     # 3 evaluations of 20 episodes each: 60 episodes per run instead of 20
REPS = 2000         # bootstrap resamples; with 3 seeds the 95% interval of the IQM is [worst, best] seed anyway
SEED = 0            # of the bootstrap resampling, so that every number here is reproducible
TOLERANCE = 1e-9    # equal scores (means of multiples of 1/20) may differ in the last float bit
SEEDS_FOR_A_VERDICT = 3  # finished seeds each side of a comparison needs; until then it is "pending"

# Zero-action success rates over 200 episodes: FetchPush from shared/reference-implementation.md, the
# others from `python results/chance.py FetchPickAndPlace-v4 FetchSlide-v4 HandManipulateEggRotate-v1
# PointMaze_Medium_Diverse_GR-v3` (which also gives FetchPush's 0.055).
CHANCE = {"FetchPush-v4": 0.055, "FetchPickAndPlace-v4": 0.025, "FetchSlide-v4": 0.0,
          "HandManipulateEggRotate-v1": 0.0, "PointMaze_Medium_Diverse_GR-v3": 0.0}

# Method folder -> name in tables and legends, in the order they are shown.
LABELS = {
    "flat": "Flat",
    "flat_capable": "Flat, capable worker",
    "flat_mrn": "Flat, MRN critic",
    "flat_concat": "Flat, concat critic",
    "hier_reg0": "Hierarchy (λ=0)",
    "hier_reg1": "Hierarchy + Reg. (λ=1)",
    "hier_quadrants_reg0": "Hierarchy, 4 quadrant workers (λ=0)",
    "hier_quadrants_reg1": "Hierarchy + Reg., 4 quadrant workers (λ=1)",
    "hier_mrn_reg1": "Hierarchy + Reg., MRN critic",
    "hier_concat_reg1": "Hierarchy + Reg., concat critic",
    "hops1": "Hierarchy + Reg., N=1 hop",
    "hops2": "Hierarchy + Reg., N=2 hops",
    "hops4": "Hierarchy + Reg., N=4 hops",
}
TITLES = {
    "exp1_pointmaze_small": "Exp. 1: PointMaze Medium, small worker (8 units)",
    "exp1_pointmaze_laptop": "Exp. 1: PointMaze Medium, small worker (8 units), laptop preset, 100 evaluation episodes",
    "exp1_fetchpush_small": "Exp. 1: FetchPush, small worker (8 units)",
    "exp1_fetchpush_authors": "Exp. 1: FetchPush, small worker (8 units), the authors' schedule, 100 evaluation episodes",
    "exp2_pointmaze_quadrants": "Exp. 2: PointMaze Medium, quadrant ensemble",
    "exp3_pointmaze_concat": "Exp. 3: PointMaze Medium, capable worker, MRN vs concat critic",
    "exp4_pointmaze_hops": "Exp. 4: PointMaze Medium, small worker, hops N",
    "exp5_pointmaze_capable": "Exp. 5: PointMaze Medium, capable worker",
}


# --- Logs ----------------------------------------------------------------------------------------
# Columns of mhrl.py's log that are text even when they look like numbers (a hash of digits only).
TEXT_COLUMNS = {"precision", "preset", "code_sha256", "code_commit", "torch_version", "cpu_amx"}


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


def experiment_logs(folder: str) -> dict[str, list[dict[str, np.ndarray]]]:
    """method_logs with every run cut to the epochs that every run of the experiment reached, so that
    all methods are scored at the same env steps. (Only exp1_pointmaze_laptop has runs of different
    lengths so far: its flat and hier lambda=1 runs trained for 30 minutes of wall clock, and flat, with
    cheaper updates, made about three times the epochs.)"""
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


def mark(runs: list[dict[str, np.ndarray]], equivalences: str = EQUIVALENCES) -> str:
    """The mark of a comparison or aggregate over these runs: UNRECORDED_MARK for logs older than the
    provenance column, nothing for runs of one recorded code; raises DifferentCode as code_class does."""
    return UNRECORDED_MARK if code_class(runs, equivalences) == UNRECORDED else ""


def with_note(table: list[str]) -> list[str]:
    """A table and, if a row carries UNRECORDED_MARK, the note that says what it means."""
    return table + ["", UNRECORDED_NOTE] if any(UNRECORDED_MARK in row for row in table) else table


def label(method: str) -> str:
    return LABELS.get(method, method)


def experiment_jobs(folder: str) -> dict[str, Job]:
    """The jobs (of results/jobs*.txt) whose logs make up an experiment, by log path: those that
    write into its method folders, some of which link to another experiment's."""
    folder = os.path.realpath(folder)
    linked = {os.path.realpath(d) for d in glob.glob(os.path.join(folder, "*")) if os.path.islink(d)}
    return {log: job for log, job in results_jobs().items()
            if os.path.dirname(os.path.dirname(log)) == folder or os.path.dirname(log) in linked}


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


def early_scores(runs: list[dict[str, np.ndarray]]) -> np.ndarray:
    """Per run: mean success over the first half of the epochs (only for claims about early learning)."""
    half = common_length(runs) // 2
    return np.array([run["success_rate"][:half].mean() for run in runs])


def planner_excess(runs: list[dict[str, np.ndarray]]) -> np.ndarray:
    """Per run: worker_loss - planner_loss (about J - Q of the direct path, Eq. 9) over the last epochs."""
    return final_scores(runs, "worker_loss") - final_scores(runs, "planner_loss")


SCORES = {"final": final_scores, "early": early_scores, "excess": planner_excess}


@contextlib.contextmanager
def seeded_resampling():
    """rliable's bootstraps draw their indices from numpy's global generator (np.random.choice) and
    ignore a random_state: the generator is seeded with SEED for the block and restored after it, so
    that an interval depends on its scores only, not on the intervals computed before it."""
    outside = np.random.get_state()
    np.random.seed(SEED)
    try:
        yield
    finally:
        np.random.set_state(outside)


def bootstrap(score_dict: dict, func):
    """rliable's get_interval_estimates (95%, percentile method) with REPS resamples, seeded."""
    with seeded_resampling():
        return rly.get_interval_estimates(score_dict, func, reps=REPS)


def iqm_interval(scores: np.ndarray) -> tuple[float, float, float]:
    """IQM over runs of one score per run, and its 95% stratified-bootstrap interval: (iqm, low, high)."""
    point, interval = bootstrap({"x": scores.reshape(-1, 1)},  # (runs, 1 task)
                                lambda s: np.array([metrics.aggregate_iqm(s)]))
    return float(point["x"][0]), float(interval["x"][0, 0]), float(interval["x"][1, 0])


def iqm_curve(curves: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-epoch IQM over runs of curves (runs, epochs) and its 95% bootstrap band: (iqm, low, high)."""
    def iqm_per_epoch(s):  # s: (runs, 1 task, epochs); the same trimmed mean as aggregate_iqm, per epoch
        return scipy.stats.trim_mean(s.reshape(-1, s.shape[-1]), proportiontocut=0.25, axis=0)
    point, interval = bootstrap({"x": curves[:, None, :]}, iqm_per_epoch)
    return point["x"], interval["x"][0], interval["x"][1]


def improvement_probability(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """P(X > Y) of rliable (Mann-Whitney over runs, ties count half) and its 95% interval: (p, low, high)."""
    point, interval = bootstrap({"x>y": [x.reshape(-1, 1), y.reshape(-1, 1)]},
                                lambda a, b: np.array([metrics.probability_of_improvement(a, b)]))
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
    x: str            # method folder, or "chance"
    relation: str     # ">" or "="
    y: str
    score: str = "final"


@dataclasses.dataclass
class Claim:
    text: str
    comparisons: list[Comparison]


# Every folder of experiment 1 but the two that the campaign on main (results/fig3.py) supersedes with
# the same schedule and at least three seeds of every method: exp1_fetchpush_authors (by fig3/fetchpush)
# and exp1_pointmaze_laptop (by fig3/pointmaze). A comparison whose methods have fewer than three
# finished seeds is pending.
EXP1 = ["exp1_pointmaze_small", "exp1_fetchpush_small", "fig3/fetchpush", "fig3/pointmaze",
        "fig3/pickandplace", "fig3/slide", "fig3/eggrotate"]
CLAIMS = [
    Claim("With a resource-constrained worker, the flat baseline consistently underperforms both "
          "hierarchical variants (Sec. 5.3.1, Fig. 3)",
          [Comparison(e, h, ">", "flat") for e in EXP1
           for h in ["hier_reg0", "hier_reg1"]]),
    Claim("... and the hierarchical variants learn effectively (Sec. 5.3.1): above chance",
          [Comparison(e, h, ">", "chance") for e in EXP1
           for h in ["hier_reg0", "hier_reg1"]]),
    Claim("Trajectory regularisation tends to help the hierarchy, most noticeably on PointMaze (Sec. 5.3.1)",
          [Comparison(e, "hier_reg1", ">", "hier_reg0") for e in EXP1]),
    Claim("Four small quadrant workers without regularisation reach a final success comparable to one "
          "capable flat worker (Sec. 5.4, Fig. 5)",
          [Comparison("exp2_pointmaze_quadrants", "hier_quadrants_reg0", "=", "flat_capable")]),
    Claim("With regularisation the quadrant ensemble learns fastest and reaches the highest success (Sec. 5.4)",
          [Comparison("exp2_pointmaze_quadrants", "hier_quadrants_reg1", ">", y, score)
           for score in ["early", "final"] for y in ["flat_capable", "hier_quadrants_reg0"]]),
    Claim("With the concat critic of Eq. (10) the flat baseline still learns (App. F, Fig. 13)",
          [Comparison("exp3_pointmaze_concat", "flat_concat", ">", "chance")]),
    Claim("... less well than with MRN (App. F)",
          [Comparison("exp3_pointmaze_concat", "flat_mrn", ">", "flat_concat")]),
    Claim("... while the hierarchy with the concat critic collapses to near-zero success (App. F)",
          [Comparison("exp3_pointmaze_concat", "hier_mrn_reg1", ">", "hier_concat_reg1")]),
    Claim("Without MRN the planner exploits a critic with no triangle inequality: its J exceeds the direct Q "
          "(App. F's explanation, Eq. 9)",
          [Comparison("exp3_pointmaze_concat", "hier_concat_reg1", ">", "hier_mrn_reg1", "excess")]),
    Claim("The number of hops makes no significant difference on PointMaze (App. A.3, Fig. 8)",
          [Comparison("exp4_pointmaze_hops", n, "=", "hops2") for n in ["hops1", "hops4"]]),
    Claim("With a capable worker the hierarchy stays competitive with the flat agent (Sec. 5.3.2, Fig. 4)",
          [Comparison("exp5_pointmaze_capable", "hier_reg1", "=", "flat_capable")]),
    Claim("On PointMaze with a capable worker the hierarchy improves faster early (Sec. 5.3.2)",
          [Comparison("exp5_pointmaze_capable", "hier_reg1", ">", "flat_capable", "early")]),
    Claim("... and Hierarchy + Regularisation does best (Sec. 5.3.2)",
          [Comparison("exp5_pointmaze_capable", "hier_reg1", ">", "flat_capable")]),
]


def side(experiment: str, method: str, score: str) -> tuple[str, np.ndarray | None, tuple[float, float, float]]:
    """(name, per-run scores or None for chance, (iqm, low, high)) of one side of a comparison."""
    folder = os.path.join(RESULTS, experiment)
    if method == "chance":
        level = CHANCE[env_of(folder)]
        return f"chance ({level:g})", None, (level, level, level)
    scores = SCORES[score](experiment_logs(folder)[method])
    return label(method), scores, iqm_interval(scores)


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


def fmt(point: float, low: float, high: float) -> str:
    return f"{point:.3f} [{low:.3f}, {high:.3f}]"


def claims_table(equivalences: str = EQUIVALENCES) -> list[str]:
    lines = ["| claim (paper) | comparison (score) | X: IQM [95% CI] | Y: IQM [95% CI] | P(X > Y) [95% CI] | verdict |",
             "|---|---|---|---|---|---|"]
    for claim in CLAIMS:
        for i, c in enumerate(claim.comparisons):
            logs = experiment_logs(os.path.join(RESULTS, c.experiment))
            names = [side(c.experiment, m, c.score)[0] if m == "chance" else label(m) for m in (c.x, c.y)]
            row = f"| {claim.text if i == 0 else '〃'} | {budget(c.experiment)}: {names[0]} {c.relation} {names[1]} ({c.score}) |"
            seeds = {m: len(logs.get(m, [])) for m in {c.x, c.y} - {"chance"}}
            if min(seeds.values()) < SEEDS_FOR_A_VERDICT:  # a study still running: no interval yet
                have = [names[k] if m == "chance" else
                        f"{label(m)}: {seeds[m]} seed{'s' * (seeds[m] != 1)} finished"
                        + (f" (a verdict needs {SEEDS_FOR_A_VERDICT})" if seeds[m] < SEEDS_FOR_A_VERDICT else "")
                        for k, m in enumerate((c.x, c.y))]
                lines.append(f"{row} {have[0]} | {have[1]} | — | **pending** |")
                continue
            try:
                marked = mark([run for m in seeds for run in logs[m]], equivalences)
            except DifferentCode as refusal:
                lines.append(f"{row} — | — | — | **{refusal}** |")
                continue
            _, x_scores, x = side(c.experiment, c.x, c.score)
            _, y_scores, y = side(c.experiment, c.y, c.score)
            p = fmt(*improvement_probability(x_scores, y_scores)) if y_scores is not None else "—"
            lines.append(f"{row} {fmt(*x)} | {fmt(*y)} | {p} | **{verdict(c.relation, x[1:], y[1:])}**{marked} |")
    return with_note(lines)


# --- Per-experiment tables and per-seed details --------------------------------------------------
def experiment_table(folder: str, equivalences: str = EQUIVALENCES) -> list[str]:
    lines = [f"| method | seeds | env steps | updates | wall minutes per run | final success per seed "
             f"(last {LAST_EPOCHS} epochs) | IQM [95% CI] |", "|---|---|---|---|---|---|---|"]
    for method, runs in experiment_logs(folder).items():
        length = common_length(runs)
        scores = final_scores(runs)
        minutes = np.mean([run["wall_seconds"][length - 1] for run in runs]) / 60
        try:
            aggregate = interval_or_pending(scores) + mark(runs, equivalences)
        except DifferentCode as refusal:
            aggregate = str(refusal)
        lines.append(f"| {label(method)} (`{method}`) | {len(runs)} | {int(runs[0]['env_steps'][length - 1]):,} | "
                     f"{int(runs[0]['updates'][length - 1]):,} | {minutes:.1f} | "
                     f"{', '.join(f'{s:.3f}' for s in scores)} | {aggregate} |")
    return with_note(lines)


def interval_or_pending(scores: np.ndarray) -> str:
    if len(scores) < SEEDS_FOR_A_VERDICT:
        return f"pending ({len(scores)} of {SEEDS_FOR_A_VERDICT} seeds)"
    return fmt(*iqm_interval(scores))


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
        if "precision" in runs[0]:  # logs since the matrix-engine issue; a run keeps one precision throughout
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
        try:
            marked = mark(runs, equivalences)
            rule = (verdict(">", iqm_interval(planned)[1:], iqm_interval(flat_acting)[1:])
                    if len(runs) >= SEEDS_FOR_A_VERDICT else "pending")
            pooled = [interval_or_pending(planned), interval_or_pending(flat_acting), rule + marked]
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
    for folder in sorted(glob.glob(os.path.join(RESULTS, "exp*_*"))):
        if not os.path.isdir(folder):
            continue
        name = os.path.basename(folder)
        print(f"## {TITLES.get(name, name)} ({name}, {env_of(folder)}, chance {CHANCE[env_of(folder)]:g})\n")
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
    print(f"## The claims (bootstrap: {REPS} resamples, seed {SEED})\n")
    print("\n".join(claims_table(args.equivalences)))


if __name__ == "__main__":
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `| head` ends it quietly, as it ends Unix tools
    main()
