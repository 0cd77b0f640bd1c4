"""bf16 matrix products against fp32: does --precision bf16 learn as fp32 does, and how much faster is it?

    python results/studies/precision_ab/precision_ab.py   # the table of results/README.md, precision_ab.png

The runs (<task>/<precision>/seed<k>.csv beside this file) come in pairs: the same flags and seed,
fp32 and bf16, started together and run side by side (one torch thread each), so that the two runs
of a pair meet the same machine load and their per-update times can be compared. The jobs are in
jobs.txt beside them.

Per run, two scores: `mean` is the success rate averaged over every epoch (the area under the
curve: how fast it learns) and `last` the last epoch's (each a 100-episode evaluation). The claim
"bf16 learns worse than fp32" is judged by the rule of results/README.md (stats.verdict on the two
methods' rliable IQM 95% intervals): it holds only if bf16's interval lies wholly below fp32's. The
per-seed differences bf16 - fp32 are printed beside it. `auto` may pick bf16 only if the claim does
not hold on every task and score.

Provenance (results/README.md, "Provenance"): a task's row and panel pool and compare its fp32 and
bf16 runs, so they take runs of one code only, by stats.mark. A task whose runs are of different code
(unless results/equivalences.txt joins them) is refused as stats.py refuses: its rows and its panel
say `refused: runs of different code (A vs B)`. Logs older than the provenance column are compared
and their verdicts and curves marked " †", with stats.UNRECORDED_NOTE below the table.
"""
from __future__ import annotations

import glob
import os
import signal
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(os.path.dirname(HERE)))  # results/
import stats  # noqa: E402  (results/stats.py)
from jobs import finished_log  # noqa: E402  (results/jobs.py)

FIGURE = os.path.join(HERE, "precision_ab.png")
TASKS = {"fetchpush_flat_capable": "FetchPush-v4, flat agent, capable worker (authors' schedule)",
         "pointmaze_hier_small": "PointMaze Medium, hierarchy + reg. (λ=1), small worker"}


def runs_of(task: str, precision: str) -> dict[int, dict[str, np.ndarray]]:
    """The finished runs (all their --epochs logged) of one task and precision, by seed."""
    return {int(os.path.basename(path)[4:-4]): stats.read_log(path)
            for path in sorted(glob.glob(os.path.join(HERE, task, precision, "seed*.csv"))) if finished_log(path)}


def per_update_ms(run: dict[str, np.ndarray]) -> float:
    updates = np.diff(np.concatenate([[0], run["updates"]]))
    return float(1000 * run["update_seconds"].sum() / max(1, updates.sum()))


def main(equivalences: str = stats.EQUIVALENCES) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, len(TASKS), figsize=(6 * len(TASKS), 4), squeeze=False)
    print("| task | score | fp32 IQM [95% CI] | bf16 IQM [95% CI] | bf16 − fp32 per seed | 'bf16 learns worse' |"
          " ms per update fp32 → bf16 (pairs side by side) |")
    print("|---|---|---|---|---|---|---|")
    any_marked = False
    for axis, (task, title) in zip(axes[0], TASKS.items()):
        fp32, bf16 = runs_of(task, "fp32"), runs_of(task, "bf16")
        seeds = sorted(s for s in fp32 if s in bf16)  # pairs whose two runs are both finished
        if not seeds:
            print(f"| {title} | no complete pair yet | | | | | |")
            axis.set(title=title, xticks=[], yticks=[])
            axis.text(0.5, 0.5, "no complete pair yet", ha="center", va="center", transform=axis.transAxes)
            continue
        try:
            marked = stats.mark([runs[s] for runs in (fp32, bf16) for s in seeds], equivalences)
        except stats.DifferentCode as refusal:
            for score in ["mean over epochs", "last epoch"]:
                print(f"| {title} | {score} | — | — | — | {refusal} | — |")
            axis.set(title=title, xticks=[], yticks=[])
            axis.text(0.5, 0.5, str(refusal), ha="center", va="center", transform=axis.transAxes)
            continue
        any_marked = any_marked or marked == stats.UNRECORDED_MARK
        length = min(len(fp32[s]["success_rate"]) for s in seeds)
        for score, cut in [("mean over epochs", slice(0, length)), ("last epoch", slice(length - 1, length))]:
            x = np.array([bf16[s]["success_rate"][cut].mean() for s in seeds])
            y = np.array([fp32[s]["success_rate"][cut].mean() for s in seeds])
            bx, by = stats.iqm_interval(x, task, "bf16", score), stats.iqm_interval(y, task, "fp32", score)
            worse = (stats.verdict(">", by[1:], bx[1:]) + marked if len(seeds) >= 3  # "fp32 > bf16"
                     else f"not judged: {len(seeds)} seed{'s' if len(seeds) > 1 else ''}, the rule needs 3")
            times = (f"{np.mean([per_update_ms(fp32[s]) for s in seeds]):.0f} → "
                     f"{np.mean([per_update_ms(bf16[s]) for s in seeds]):.0f}") if score.startswith("mean") else ""
            print(f"| {title} | {score} | {stats.fmt(*by)} | {stats.fmt(*bx)} | "
                  f"{', '.join(f'{d:+.2f}' for d in x - y)} | {worse} | {times} |")
        steps = fp32[seeds[0]]["env_steps"][:length]
        for precision, runs, colour in [("fp32", fp32, "tab:blue"), ("bf16", bf16, "tab:orange")]:
            curves = np.stack([runs[s]["success_rate"][:length] for s in seeds])
            point, low, high = stats.iqm_curve(curves, task, precision)
            axis.plot(steps, point, color=colour, marker=".", label=f"{precision} ({len(seeds)} seeds){marked}")
            axis.fill_between(steps, low, high, color=colour, alpha=0.2)
        chance = stats.CHANCE["FetchPush-v4" if task.startswith("fetchpush") else "PointMaze_Medium_Diverse_GR-v3"]
        axis.axhline(chance, color="grey", linestyle=":", label=f"chance, zero action ({chance:g})")
        axis.set(title=title, xlabel="env steps", ylabel="success rate (100 episodes)")
        axis.grid(alpha=0.3)
        axis.legend()
    if any_marked:
        print(f"\n{stats.UNRECORDED_NOTE}")
    figure.suptitle("--precision bf16 against fp32: IQM over seeds, band its 95% CI (stratified bootstrap)")
    figure.tight_layout()
    figure.savefig(FIGURE, dpi=110)


if __name__ == "__main__":
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `| head` ends it quietly, as it ends Unix tools
    main()
