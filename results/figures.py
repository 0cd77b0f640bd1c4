"""The paper's ablation and baseline figures (Figs. 4, 5, 8, 10-13), each from its logs in
results/fig<N>/<method>/seed<k>.csv (jobs: results/fig<N>/jobs.txt), drawn beside the runs it is
compared with (Figure 3's, Figure 4's, or HIRO's other workers).

    python results/figures.py              # every figure: its table, its claims' rows, its .png in its folder
    python results/figures.py fig13 fig8   # some of them

Per figure: the table of results/stats.py (per method: seeds, budget, final score per seed, IQM [95%
CI]), the claims-table rows of its comparisons (stats.CLAIMS; verdicts by the rule of
results/README.md), and the picture: the success rate against env steps, the IQM over seeds with its
95% band, to the epoch every run of the figure reached (left); each run's final score, seed by seed,
with the IQM and its interval (right: the runs of one seed play the same evaluation episodes, so a
seed low in every method is a hard seed). A figure with no finished run of its own says so and draws nothing.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import sys
import textwrap

import numpy as np

import stats  # results/stats.py, beside this file

RESULTS = stats.RESULTS


@dataclasses.dataclass
class Figure:
    title: str
    curves: list[tuple[str, str, str]]  # (experiment folder under results/, method, legend label)
    folder: str = ""  # its own experiment folder under results/, if not its name (Fig. 12 has two)


def folder_of(name: str) -> str:
    return FIGURES[name].folder or name


FIGURES = {
    "fig13": Figure("Fig. 13 (App. F): the critic without MRN, FetchPush, small worker (8 units), bf16", [
        ("fig3/fetchpush", "hier_reg1", "Hierarchy (λ=1), MRN critic (Fig. 3)"),
        ("fig13", "hier_concat", "Hierarchy (λ=1), concat critic"),
        ("fig3/fetchpush", "flat", "Flat, MRN critic (Fig. 3)"),
        ("fig13", "flat_concat", "Flat, concat critic")]),
    "fig8": Figure("Fig. 8 (App. A.3): the planner's hops N (Eq. 8), FetchPush, hierarchy λ=1, small worker, bf16", [
        ("fig8", "hops1", "N = 1"),
        ("fig3/fetchpush", "hier_reg1", "N = 2 (Fig. 3's λ=1)"),
        ("fig8", "hops4", "N = 4")]),
    "fig4": Figure("Fig. 4 (Sec. 5.3.2): the capable worker (3 × 256), FetchPush, bf16", [
        ("fig4", "flat_capable", "Flat, capable worker"),
        ("fig4", "hier_capable", "Hierarchy (λ=1), capable worker"),
        ("fig3/fetchpush", "flat", "Flat, small worker (Fig. 3)"),
        ("fig3/fetchpush", "hier_reg1", "Hierarchy (λ=1), small worker (Fig. 3)")]),
    "fig5": Figure("Fig. 5 (Sec. 5.4): four small quadrant workers, PointMaze Medium, laptop preset, bf16", [
        ("fig5", "flat_capable", "Flat, capable worker"),
        ("fig5", "hier_quadrants_reg0", "Quadrants (λ=0)"),
        ("fig5", "hier_quadrants_reg1", "Quadrants (λ=1)"),
        ("fig3/pointmaze", "hier_reg1", "Hierarchy (λ=1), one small worker (Fig. 3)")]),
    "fig10": Figure("Fig. 10 (App. B): HIRO, capable (2 × 300) against small (2 × 8) worker, PointMaze Medium, dense reward", [
        ("fig10", "hiro_capable", "HIRO, capable worker"),
        ("fig10", "hiro_small", "HIRO, small worker")]),
    "fig11": Figure("Fig. 11 (App. D): HIRO + Freeze, capable against small worker, PointMaze Medium, dense reward", [
        ("fig11", "hiro_freeze_capable", "HIRO + Freeze, capable worker"),
        ("fig11", "hiro_freeze_small", "HIRO + Freeze, small worker"),
        ("fig10", "hiro_capable", "HIRO, capable worker (Fig. 10)"),
        ("fig10", "hiro_small", "HIRO, small worker (Fig. 10)")]),
    "fig12-fetchpush": Figure("Fig. 12 (App. E): sparse reward, capable workers, FetchPush", [
        ("fig4", "hier_capable", "Ours: hierarchy (λ=1), capable worker (Fig. 4)"),
        ("fig12/fetchpush", "hiro_capable", "HIRO, capable worker"),
        ("fig12/fetchpush", "hiro_freeze_capable", "HIRO + Freeze, capable worker")], folder="fig12/fetchpush"),
    "fig12-pointmaze": Figure("Fig. 12 (App. E): sparse reward, capable workers, PointMaze Medium", [
        ("fig12/pointmaze", "hier_capable", "Ours: hierarchy (λ=1), capable worker"),
        ("fig12/pointmaze", "hiro_capable", "HIRO, capable worker"),
        ("fig12/pointmaze", "hiro_freeze_capable", "HIRO + Freeze, capable worker")], folder="fig12/pointmaze"),
}
COLOURS = ["tab:green", "tab:red", "tab:blue", "tab:purple", "tab:orange"]


def figure_runs(name: str) -> dict[tuple[str, str], list[dict[str, np.ndarray]]]:
    """{(experiment, method): finished runs} of a figure's curves that have any, each cut to the
    epochs every one of them reached."""
    found = {(experiment, method): runs for experiment, method, _ in FIGURES[name].curves
             if (runs := stats.experiment_logs(os.path.join(RESULTS, experiment)).get(method))}
    if not found:
        return {}
    length = min(stats.common_length(runs) for runs in found.values())
    return {key: [{k: v[:length] for k, v in run.items()} for run in runs] for key, runs in found.items()}


def claim_rows(name: str, equivalences: str = stats.EQUIVALENCES) -> list[str]:
    """The claims-table rows of the comparisons made in this figure's folder."""
    table = stats.claims_table(equivalences, experiments={folder_of(name)})
    return table if len(table) > 2 else []


def plot(name: str, out: str | None = None, equivalences: str = stats.EQUIVALENCES) -> str | None:
    """The figure's picture, or None while its own folder has no finished run. A method whose seeds
    ran different code gets no curve (stderr says so)."""
    runs_of = figure_runs(name)
    if not any(experiment == folder_of(name) for experiment, _ in runs_of):  # the others' runs alone are theirs
        return None
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    figure, (curves, finals) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [3, 2]})
    shown = []
    for k, (experiment, method, label) in enumerate(FIGURES[name].curves):
        runs = runs_of.get((experiment, method))
        if not runs:
            continue
        marked = stats.curve_mark(runs, equivalences, f"figures.py: {experiment} {method}")
        if marked is None:
            continue
        colour = COLOURS[k % len(COLOURS)]
        stats.draw_iqm_curve([(curves, runs[0]["env_steps"])], np.stack([run["success_rate"] for run in runs]),
                             colour, label, marked, experiment, method)
        scores = stats.final_scores(runs)
        seeds = stats.method_seeds(os.path.join(RESULTS, experiment), method)
        x = len(shown)
        finals.scatter(np.full(len(scores), x) + np.linspace(-0.12, 0.12, len(scores)), scores, color=colour, s=14)
        for seed, jitter, score in zip(seeds, np.linspace(-0.12, 0.12, len(scores)), scores):
            finals.annotate(str(seed), (x + jitter, score), xytext=(3, 0), textcoords="offset points", fontsize=6)
        if len(runs) >= stats.SEEDS_FOR_A_VERDICT:  # an interval only where the tables give one
            point, lo, hi = stats.iqm_interval(scores, experiment, method, "final")
            finals.errorbar([x + 0.3], [point], yerr=[[point - lo], [hi - point]], color=colour, fmt="D", ms=4,
                            capsize=3)
        shown.append(label)
    chance = stats.CHANCE[stats.env_of(os.path.join(RESULTS, folder_of(name)))]
    for axis in (curves, finals):
        axis.axhline(chance, color="0.3", ls=":", lw=1.2, label=f"chance ({chance:g})")
        axis.set_ylim(-0.03, 1.03)
        axis.grid(alpha=0.3)
    curves.set_xlabel("env steps")
    curves.xaxis.set_major_formatter(lambda v, _: f"{v / 1000:g}k")
    curves.set_ylabel("success rate")
    curves.legend(fontsize=7, loc="upper left")
    curves.set_title("IQM over seeds, band its 95% CI", fontsize=9)
    finals.set_xticks(range(len(shown)), [textwrap.fill(s, 18) for s in shown], fontsize=7)
    finals.set_title(f"final score (last {stats.LAST_EPOCHS} evaluations) per seed; ◆ IQM [95% CI]", fontsize=9)
    figure.suptitle(FIGURES[name].title, fontsize=10)
    figure.tight_layout()
    out = out or os.path.join(RESULTS, folder_of(name), f"{name}.png")
    figure.savefig(out, dpi=110)
    plt.close(figure)
    return out


def report(name: str, equivalences: str = stats.EQUIVALENCES) -> list[str]:
    folder = os.path.join(RESULTS, folder_of(name))
    done, planned = stats.progress(folder)
    lines = [f"## {FIGURES[name].title} ({done} of {planned} runs finished)", ""]
    if done:
        lines += stats.experiment_table(folder, equivalences) + [""] + stats.experiment_details(folder) + [""]
        planner = stats.planner_table(folder, equivalences)
        if planner:
            lines += [f"What the planner does (last {stats.LAST_EPOCHS} scored epochs):", ""] + planner + [""]
    rows = claim_rows(name, equivalences)
    if rows:
        lines += rows + [""]
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("figures", nargs="*", metavar="FIGURE", help=f"which figures [all: {' '.join(FIGURES)}]")
    args = parser.parse_args(argv)
    if unknown := [name for name in args.figures if name not in FIGURES]:
        parser.error(f"no figure {unknown[0]} (there are {', '.join(FIGURES)})")
    for name in args.figures or FIGURES:
        print("\n".join(report(name)))
        out = plot(name)
        print(f"wrote {os.path.relpath(out, os.path.dirname(RESULTS))}\n" if out else "no finished run: no picture\n")
    return 0


if __name__ == "__main__":
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `| head` ends it quietly
    sys.exit(main())
