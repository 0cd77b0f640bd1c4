"""Figure 3 of the paper on its five tasks (Sec. 5.3.1: with the small worker the hierarchy beats the
flat agent), from the logs of results/fig3/<task>/<method>/seed<N>.csv (jobs: results/fig3/jobs.txt).

    python results/fig3.py               # the table, the aggregate, the pilots, fig3/fig3.png, fig3/aggregate.png
    python results/fig3.py --follow-up   # the jobs-file lines of the seeds that follow the pilots
    python results/fig3.py --aggregate-over fig3/fetchpush fig3/pointmaze   # the aggregate over some tasks only

The table: per task and method, the final score (mean success of the last stats.LAST_EPOCHS
evaluations) as an IQM over seeds with its 95% interval, the verdicts of "X > flat" and "X > chance"
by the rule of results/README.md (stats.verdict), P(X > flat), and the budget the runs were scored at.
A task with fewer than stats.SEEDS_FOR_A_VERDICT finished seeds of a method is pending; one that never
ran says so. Runs of different code are refused, unless results/equivalences.txt joins them.

The aggregate, over the tasks where all three methods have at least SEEDS_FOR_A_VERDICT seeds: rliable's
IQM across tasks (stratified bootstrap over runs within tasks, on the first n seeds of every task and
method, n the smallest count among them), the performance profile (the fraction of runs whose final
score exceeds tau), and P(hierarchy > flat) averaged over tasks, each with its 95% interval.

The figure: one column per task, success against env steps (top) and wall minutes (bottom), the IQM
over seeds with its 95% band to the epoch every run of the task reached, and the zero-action chance
level. A run that went on past that epoch (a pilot, before its follow-up seeds ran fewer epochs)
continues as a thin dashed line of its own.

The pilots (the rule fixed before any pilot ran): on each task of PILOTS, seed 0 of flat and of
hier λ=1 at the authors' schedule. The hierarchy has *left chance* at the first epoch e at which its
success (100 evaluation episodes) is at least the zero-action chance level + LEFT_CHANCE_BY, there
and at the next evaluation: two in a row, so that one lucky evaluation does not count (0.05 is five
more successes in 100 episodes than the zero action, and e.g. 5/100 has a 95% Clopper-Pearson lower
end of 0.016). The seeds that follow run e + EPOCHS_PAST epochs (at least 4 past e). A
pilot whose hierarchy has not left chance by its last epoch says so, with its minutes per epoch.
"""
from __future__ import annotations

import argparse
import os
import signal
import sys

import numpy as np

import jobs  # results/jobs.py, beside this file
import stats  # results/stats.py
from rliable import library as rly
from rliable import metrics

RESULTS = stats.RESULTS
TASKS = {  # the paper's Fig. 3 order: folder under results/ -> (env, title)
    "fig3/pickandplace": ("FetchPickAndPlace-v4", "FetchPickAndPlace"),
    "fig3/slide": ("FetchSlide-v4", "FetchSlide"),
    "fig3/fetchpush": ("FetchPush-v4", "FetchPush"),
    "fig3/eggrotate": ("HandManipulateEggRotate-v1", "HandManipulateEggRotate"),
    "fig3/pointmaze": ("PointMaze_Medium_Diverse_GR-v3", "PointMaze Medium (laptop preset)"),
}
METHODS = ["flat", "hier_reg0", "hier_reg1"]
HIERARCHIES = ["hier_reg0", "hier_reg1"]
FIGURE = os.path.join(RESULTS, "fig3", "fig3.png")
AGGREGATE_FIGURE = os.path.join(RESULTS, "fig3", "aggregate.png")
STYLES = {"flat": "tab:blue", "hier_reg0": "tab:orange", "hier_reg1": "tab:green"}
PILOTS = ["fig3/pickandplace", "fig3/slide", "fig3/eggrotate"]
LEFT_CHANCE_BY = 0.05  # success above the zero action's that counts as having left chance
EPOCHS_PAST = 4        # epochs the seeds after a pilot run past the one where it left chance


def task_logs(task: str, cut: bool = True) -> dict[str, list[dict[str, np.ndarray]]]:
    """{method: finished runs} of a task, each cut to the epochs every run of the task reached (what
    the table scores), or whole (the pilots' report, and a run's own epochs past that in the figure)."""
    folder = os.path.join(RESULTS, task)
    return stats.experiment_logs(folder) if cut else stats.method_logs(folder)


def budget(runs: list[dict[str, np.ndarray]]) -> str:
    """'600k steps, 24k updates (12 epochs)': where the runs of a task are scored."""
    length = stats.common_length(runs)
    return (f"{int(runs[0]['env_steps'][length - 1]) // 1000}k steps, "
            f"{int(runs[0]['updates'][length - 1]) // 1000}k updates ({length} epochs)")


def precisions(runs: list[dict[str, np.ndarray]]) -> str:
    return "/".join(sorted({p for run in runs for p in run.get("precision", ["?"])}))


def table(equivalences: str = stats.EQUIVALENCES) -> list[str]:
    lines = ["| task | budget | method | seeds | final score per seed | precision | final score: IQM [95% CI] "
             "| P(X > flat) [95% CI] | X > flat | X > chance |", "|---|---|---|---|---|---|---|---|---|---|"]
    for task, (env, title) in TASKS.items():
        logs = task_logs(task)
        if not logs:
            lines.append(f"| {title} | — | — | 0 | — | — | not run yet | — | — | — |")
            continue
        chance = stats.CHANCE[env]
        scored = budget(next(iter(logs.values())))
        try:
            marked = stats.mark([run for runs in logs.values() for run in runs], equivalences)
        except stats.DifferentCode as refusal:
            lines.append(f"| {title} | {scored} | all | — | — | — | **{refusal}** | — | — | — |")
            continue
        if len({precisions(runs) for runs in logs.values()}) > 1:  # a task's comparison never mixes them
            lines.append(f"| {title} | {scored} | all | — | — | mixed | **refused: runs of different precision** "
                         "| — | — | — |")
            continue
        flat = logs.get("flat", [])
        flat_scores = stats.final_scores(flat) if flat else None
        flat_interval = stats.iqm_interval(flat_scores, task, "flat", "final") if flat else None
        flat_ready = flat and len(flat) >= stats.SEEDS_FOR_A_VERDICT
        for method in METHODS:
            runs = logs.get(method, [])
            if not runs:
                lines.append(f"| {title} | {scored} | {stats.label(method)} | 0 | — | — | not run yet | — | — | — |")
                continue
            scores = stats.final_scores(runs)
            ready = len(runs) >= stats.SEEDS_FOR_A_VERDICT
            interval = stats.iqm_interval(scores, task, method, "final")  # the claims table's, seeded alike
            score = stats.fmt(*interval) if ready else f"pending ({len(runs)} of {stats.SEEDS_FOR_A_VERDICT} seeds)"
            versus_flat = above_flat = "—"
            if method != "flat":
                if ready and flat_ready:
                    versus_flat = stats.fmt(*stats.improvement_probability(scores, flat_scores, task, method, "flat",
                                                                           "final"))
                    above_flat = stats.verdict(">", interval[1:], flat_interval[1:]) + marked
                else:
                    above_flat = "pending"
            above_chance = stats.verdict(">", interval[1:], (chance, chance)) + marked if ready else "pending"
            per_seed = ", ".join(f"{x:.3f}" for x in scores)
            lines.append(f"| {title} | {scored} | {stats.label(method)} | {len(runs)} | {per_seed} | {precisions(runs)} | "
                         f"{score}{marked if ready else ''} | {versus_flat} | {above_flat} | {above_chance} |")
    return stats.with_note(lines)


def aggregate_scores(over: list[str] | None = None) -> tuple[list[str], dict[str, np.ndarray]]:
    """(tasks, {method: final scores (runs, tasks)}) over the tasks (of `over`, default all; each once, in
    TASKS order) where every method has enough seeds."""
    tasks, per_task = [], {}
    for task in [t for t in TASKS if over is None or t in over]:
        logs = task_logs(task)
        if all(len(logs.get(m, [])) >= stats.SEEDS_FOR_A_VERDICT for m in METHODS):
            tasks.append(task)
            per_task[task] = {m: stats.final_scores(logs[m]) for m in METHODS}
    if not tasks:
        return [], {}
    runs = min(len(per_task[t][m]) for t in tasks for m in METHODS)
    return tasks, {m: np.stack([per_task[t][m][:runs] for t in tasks], axis=1) for m in METHODS}


def aggregate(equivalences: str = stats.EQUIVALENCES, over: list[str] | None = None
              ) -> tuple[list[str], dict[str, np.ndarray]]:
    tasks, scores = aggregate_scores(over)
    if len(tasks) < 2:
        return [f"The aggregate over tasks waits for two tasks with {stats.SEEDS_FOR_A_VERDICT} finished seeds of "
                f"every method; {len(tasks)} so far."], {}
    try:
        stats.code_class([run for t in tasks for runs in task_logs(t).values() for run in runs], equivalences)
    except stats.DifferentCode as refusal:
        return [f"The aggregate over tasks: {refusal}."], {}
    names = ", ".join(TASKS[t][1] for t in tasks)
    runs = scores["flat"].shape[0]
    lines = [f"Over {len(tasks)} tasks ({names}), {runs} runs per task and method, its first {runs} seeds "
             f"(rliable's aggregate takes as many runs on every task; bootstrap: {stats.REPS} resamples, "
             "each seeded by its comparison):", "",
             "| method | IQM across tasks [95% CI] | P(X > flat) over tasks [95% CI] |", "|---|---|---|"]
    point, interval = stats.bootstrap(scores, lambda s: np.array([metrics.aggregate_iqm(s)]), "aggregate", *tasks)
    for method in METHODS:
        improvement = "—"
        if method != "flat":
            p, p_interval = stats.bootstrap({f"{method} > flat": [scores[method], scores["flat"]]},
                                            lambda x, y: np.array([metrics.probability_of_improvement(x, y)]),
                                            "aggregate", *tasks)
            p, p_interval = p[f"{method} > flat"], p_interval[f"{method} > flat"]
            improvement = stats.fmt(p[0], p_interval[0, 0], p_interval[1, 0])
        lines.append(f"| {stats.label(method)} | {stats.fmt(point[method][0], interval[method][0, 0], interval[method][1, 0])} "
                     f"| {improvement} |")
    return lines, scores


def plot_curves(out: str | None = None, equivalences: str = stats.EQUIVALENCES) -> str:
    """The curves of every task; a method whose seeds ran different code gets no curve (stderr says so)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    figure, axes = plt.subplots(2, len(TASKS), figsize=(4.2 * len(TASKS), 7.2), squeeze=False)
    for column, (task, (env, title)) in enumerate(TASKS.items()):
        by_steps, by_minutes = axes[0, column], axes[1, column]
        logs = task_logs(task, cut=False)
        length = min((stats.common_length(runs) for runs in logs.values()), default=0)  # the table's budget
        for method in METHODS:
            runs = logs.get(method, [])
            if not runs:
                continue
            marked = stats.curve_mark(runs, equivalences, f"fig3.py: {task} {method}")
            if marked is None:
                continue
            minutes = np.mean([run["wall_seconds"][:length] for run in runs], axis=0) / 60
            stats.draw_iqm_curve([(by_steps, runs[0]["env_steps"][:length]), (by_minutes, minutes)],
                                 np.stack([run["success_rate"][:length] for run in runs]), STYLES[method],
                                 stats.label(method), marked, task, method)
            longer = [run for run in runs if len(run["success_rate"]) > length]
            tail = slice(length - 1, None)  # from the last common epoch on, so that the lines join
            label = f"{stats.label(method)}: {len(longer)} seed{'s' * (len(longer) != 1)} past epoch {length}"
            for k, run in enumerate(longer):
                for axis, x in [(by_steps, run["env_steps"]), (by_minutes, run["wall_seconds"] / 60)]:
                    axis.plot(x[tail], run["success_rate"][tail], color=STYLES[method], ls="--", lw=0.9,
                              label=label if k == 0 else "_nolegend_")
        chance = stats.CHANCE[env]
        for axis in (by_steps, by_minutes):
            axis.axhline(chance, color="0.3", ls=":", lw=1.2, label=f"chance ({chance:g})")
            axis.grid(alpha=0.3)
            axis.set_ylim(-0.03, 1.03)
            if not logs:
                axis.text(0.5, 0.5, "not run yet", ha="center", va="center", transform=axis.transAxes, color="0.4")
                axis.set_xticks([])  # no axis to read: its range is not known yet
            else:
                axis.legend(fontsize=7, loc="upper left")
        by_steps.set_title(title, fontsize=10)
        by_steps.set_xlabel("env steps")
        by_steps.xaxis.set_major_formatter(lambda x, _: f"{x / 1000:g}k")
        by_minutes.set_xlabel("wall minutes (mean over seeds)")
        if column == 0:
            by_steps.set_ylabel("success rate")
            by_minutes.set_ylabel("success rate")
    figure.suptitle("Fig. 3 on the five tasks, small worker (8 units): IQM over seeds of the success rate, "
                    "band its 95% CI (stratified bootstrap over seeds)", fontsize=10)
    figure.tight_layout()
    out = out or FIGURE
    figure.savefig(out, dpi=110)
    plt.close(figure)
    return out


def plot_aggregate(scores: dict[str, np.ndarray], out: str | None = None) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    taus = np.linspace(0.0, 1.0, 101)
    with stats.seeded_resampling("performance profile"):
        profiles, bands = rly.create_performance_profile(scores, taus, reps=stats.REPS)
    figure, axis = plt.subplots(figsize=(5.5, 4))
    for method in METHODS:
        axis.plot(taus, profiles[method], color=STYLES[method], label=stats.label(method))
        axis.fill_between(taus, bands[method][0], bands[method][1], color=STYLES[method], alpha=0.15, lw=0)
    axis.set_xlabel("final success rate τ")
    axis.set_ylabel("fraction of runs with score > τ")
    axis.set_title(f"Performance profile over {scores['flat'].shape[1]} tasks, "
                   f"{scores['flat'].shape[0]} runs each (95% bands)", fontsize=9)
    axis.grid(alpha=0.3)
    axis.legend(fontsize=8)
    figure.tight_layout()
    out = out or AGGREGATE_FIGURE
    figure.savefig(out, dpi=120)
    plt.close(figure)
    return out


def left_chance(success: np.ndarray, chance: float) -> int | None:
    """The first epoch (from 1) at which success >= chance + LEFT_CHANCE_BY there and at the next one."""
    above = np.asarray(success) >= chance + LEFT_CHANCE_BY - 1e-9
    return next((i + 1 for i in range(len(above) - 1) if above[i] and above[i + 1]), None)


def pilots() -> list[str]:
    """Per pilot task: both seed-0 curves, where the hierarchy left chance, and how long the seeds after
    it run."""
    lines = ["| task | chance | method | success at epochs 1, 2, ... (seed 0) | minutes per epoch | "
             "hierarchy left chance at | epochs for the seeds that follow |", "|---|---|---|---|---|---|---|"]
    for task in PILOTS:
        env, title = TASKS[task]
        logs = {method: runs[0] for method, runs in task_logs(task, cut=False).items()
                if method in ("flat", "hier_reg1") and runs}
        if "hier_reg1" not in logs:
            lines.append(f"| {title} | {stats.CHANCE[env]:g} | — | not run yet | — | — | — |")
            continue
        hier = logs["hier_reg1"]["success_rate"]
        left = left_chance(hier, stats.CHANCE[env])
        verdict = (f"epoch {left}" if left else f"not by epoch {len(hier)} (the last)")
        follow = str(left + EPOCHS_PAST) if left else "—"
        for method, run in logs.items():
            curve = ", ".join(f"{x:.2f}" for x in run["success_rate"])
            minutes = run["wall_seconds"][-1] / 60 / len(run["wall_seconds"])
            is_hierarchy = method == "hier_reg1"
            lines.append(f"| {title} | {stats.CHANCE[env]:g} | {stats.label(method)} | {curve} | {minutes:.1f} | "
                         f"{verdict if is_hierarchy else ''} | {follow if is_hierarchy else ''} |")
    return lines


def job_line(task: str, method: str, seed: int, epochs: int) -> str:
    """A line of results/fig3/jobs.txt (its log relative to results/fig3/), as the pilots' lines are written."""
    env = TASKS[task][0]
    agent = ("--agent flat --worker small" if method == "flat" else
             f"--agent hier --worker small --reg {method.removeprefix('hier_reg')}")
    acting = "" if method == "flat" else " --flat-acting-every 1"
    return (f"{task.removeprefix('fig3/')}/{method}/seed{seed}.csv --env {env} {agent} --epochs {epochs} --eval-episodes 100"
            f"{acting} --seed {seed} --precision bf16")


def follow_up_jobs(seeds: int = 3) -> list[str]:
    """The jobs-file lines of the seeds that follow the pilots: flat, hier λ=0 and hier λ=1 on seeds
    0..seeds-1 to e + EPOCHS_PAST epochs, for each pilot whose hierarchy left chance at e. The pilots'
    own two jobs (seed 0 of flat and λ=1) are not repeated when they already run that long, and are
    given the new length (they resume) when they do not. λ=0 on PickAndPlace and Slide comes last (the
    campaign ran them last)."""
    first, last = [], []
    for task in PILOTS:
        runs = task_logs(task, cut=False)
        if "hier_reg1" not in runs or "flat" not in runs:
            first.append(f"# {task}: its pilot has not finished")
            continue
        left = left_chance(runs["hier_reg1"][0]["success_rate"], stats.CHANCE[TASKS[task][0]])
        if left is None:
            first.append(f"# {task}: the pilot's hierarchy did not leave chance; no seeds follow")
            continue
        epochs = left + EPOCHS_PAST
        lines = {method: [job_line(task, method, k, epochs) for k in range(seeds)] for method in METHODS}
        for method in ("flat", "hier_reg1"):  # the pilots' jobs
            lines[method].pop(0)
            pilot = jobs.results_jobs().get(os.path.realpath(os.path.join(RESULTS, task, method, "seed0.csv")))
            if pilot is None or (pilot.epochs or 0) < epochs:
                first.append(f"# {task.removeprefix('fig3/')}/{method}/seed0.csv: give it --epochs {epochs} "
                             "(it resumes from its checkpoint)")
        block = [f"# {task}: its pilot's hierarchy left chance at epoch {left}, so {epochs} epochs"]
        block += [line for pair in zip(lines["flat"], lines["hier_reg1"]) for line in pair]
        (last if task in ("fig3/pickandplace", "fig3/slide") else block).extend(lines["hier_reg0"])
        first += block
    return first + last


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--follow-up", action="store_true",
                        help="print the jobs-file lines of the seeds that follow the pilots, and stop")
    parser.add_argument("--aggregate-over", nargs="+", metavar="TASK", choices=list(TASKS),
                        help="print rliable's aggregate over these tasks only (folders under results/, "
                             "e.g. fig3/fetchpush fig3/pointmaze), and stop")
    args = parser.parse_args(argv)
    if args.follow_up:
        print("\n".join(follow_up_jobs()))
        return 0
    if args.aggregate_over:
        print("\n".join(aggregate(over=args.aggregate_over)[0]))
        return 0
    print("## Figure 3 on the five tasks\n")
    print("\n".join(table()) + "\n")
    lines, scores = aggregate()
    print("\n".join(lines) + "\n")
    print("## The pilots\n")
    print("\n".join(pilots()) + "\n")
    print(f"wrote {os.path.relpath(plot_curves(), os.path.dirname(stats.RESULTS))}")
    if scores:
        print(f"wrote {os.path.relpath(plot_aggregate(scores), os.path.dirname(stats.RESULTS))}")
    return 0


if __name__ == "__main__":
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `| head` ends it quietly
    sys.exit(main())
