"""The laptop preset's targets: what success the hierarchy and the flat agent reach within 30 minutes.

    python results/run.py results/studies/laptop_preset/laptop_pointmaze/jobs.txt --commit   # the runs
    python results/studies/laptop_preset/laptop_targets.py                                   # their table

Each run of laptop_pointmaze/jobs.txt (beside this file) trains at `--preset laptop` for `--minutes 30` of wall
clock (two runs side by side on two cores) and evaluates 100 episodes after every epoch. A run's
score is the success of its last evaluation within the budget: the last log row whose wall_seconds
is at most 60 x 30 (--minutes stops at the first epoch end *after* 30 minutes; that row stays in the
log but does not count). Per env and method the table gives every seed's score and when it was
measured, the mean (the targets are stated on the mean: >= 0.5, stretch 0.8) and the rliable IQM with
its 95% interval, and the verdict of the rule of results/README.md on "hierarchy > flat"; beside
them, per seed, the mean over the evaluations of the budget's last third and the best evaluation,
which show how steady the curve is where it is scored.

Provenance (results/README.md, "Provenance"): the mean, the IQM, the target and the verdict pool or
compare runs, so they take runs of one code only, by stats.mark: for a method whose scored runs are of
different code (unless results/equivalences.txt joins them) they give way to `refused: runs of
different code (A vs B)`, and so does the verdict when hierarchy and flat differ. Logs older than
the provenance column are scored and their IQM and verdict marked " †", with stats.UNRECORDED_NOTE
below the table.
"""
from __future__ import annotations

import glob
import os
import signal
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.dirname(os.path.dirname(HERE))]  # this folder and results/
import stats  # noqa: E402  (results/stats.py)
from tune_laptop import TARGET  # noqa: E402  (the target the study aimed at)

BUDGET_MINUTES = 30.0
STRETCH = 0.8


def score(run: dict[str, np.ndarray], minutes: float = BUDGET_MINUTES) -> tuple[float, float, int] | None:
    """(success, minutes, env steps) of the last evaluation within the budget; None if there is none."""
    within = np.flatnonzero(run["wall_seconds"] <= 60 * minutes)
    if not len(within):
        return None
    i = within[-1]
    return float(run["success_rate"][i]), float(run["wall_seconds"][i] / 60), int(run["env_steps"][i])


def late_mean_and_best(run: dict[str, np.ndarray], minutes: float = BUDGET_MINUTES) -> tuple[float, float]:
    """Mean success over the evaluations of the budget's last third, and the best one within it: how
    steady the curve is where it is scored (a context for the score, not the score)."""
    minute = run["wall_seconds"] / 60
    within = run["success_rate"][minute <= minutes]
    late = run["success_rate"][(minute > 2 * minutes / 3) & (minute <= minutes)]
    return float(late.mean()) if len(late) else float("nan"), float(within.max()) if len(within) else float("nan")


def table(folder: str, equivalences: str = stats.EQUIVALENCES) -> list[str]:
    """Markdown rows for one env's folder (laptop_<env>/<method>/seed<k>.csv beside this file)."""
    rows, scores, scored_runs = [], {}, {}
    for method, runs in stats.method_logs(folder).items():
        scored_runs[method] = [run for run in runs if score(run) is not None]
        measured = [score(run) for run in scored_runs[method]]
        if not measured:
            continue
        seeds = ", ".join(f"{s:.2f} ({m:.1f} min, {steps // 1000}k steps)" for s, m, steps in measured)
        context = ", ".join(f"{late:.2f} / {best:.2f}" for late, best in map(late_mean_and_best, runs))
        try:
            marked = stats.mark(scored_runs[method], equivalences)
        except stats.DifferentCode as refusal:  # the per-seed scores stand; what pools them does not
            rows.append(f"| {stats.label(method)} | {len(measured)} | {seeds} | — | {refusal} | — | {context} |")
            continue
        success = np.array([s[0] for s in measured])
        scores[method] = success
        iqm, low, high = stats.iqm_interval(success, "laptop targets", os.path.basename(folder), method)
        mean = success.mean()
        met = "stretch met" if mean >= STRETCH else "met" if mean >= TARGET else "not met"
        rows.append(f"| {stats.label(method)} | {len(measured)} | {seeds} | {mean:.3f} | "
                    f"{iqm:.3f} [{low:.3f}, {high:.3f}]{marked} | {met} | {context} |")
    header = ["| method | seeds | success at the last evaluation within 30 min, per seed | mean | IQM [95% CI] | "
              f"target (mean >= {TARGET}) | per seed: mean over minutes 20-30 / best evaluation within 30 min |",
              "|---|---|---|---|---|---|---|"]
    compared = scored_runs.get("hier_reg1", []), scored_runs.get("flat", [])
    if min(map(len, compared)) >= 3:
        try:
            marked = stats.mark(compared[0] + compared[1], equivalences)
            hier, flat = (stats.iqm_interval(scores[m], "laptop targets", os.path.basename(folder), m)[1:]
                          for m in ("hier_reg1", "flat"))
            claim = f"**{stats.verdict('>', hier, flat)}**{marked}"
        except stats.DifferentCode as refusal:
            claim = f"**{refusal}**"
        rows.append(f"\n'Hierarchy > flat' within 30 minutes (the rule of results/README.md): {claim}")
    return stats.with_note(header + rows)


def main() -> None:
    folders = sorted(f for f in glob.glob(os.path.join(HERE, "laptop_*")) if os.path.isdir(f))
    if not folders:
        print("no runs yet: python results/run.py results/studies/laptop_preset/laptop_pointmaze/jobs.txt --commit")
    for folder in folders:
        print(f"## {os.path.basename(folder)} ({stats.env_of(folder)}; chance {stats.CHANCE.get(stats.env_of(folder), 0):g})\n")
        print("\n".join(table(folder)) + "\n")


if __name__ == "__main__":
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `| head` ends it quietly, as it ends Unix tools
    main()
