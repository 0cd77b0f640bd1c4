"""results/fig3.py: the Fig. 3 table and aggregate apply the verdict and provenance rules of results/README.md."""
from __future__ import annotations

import os
import sys

import pytest

import fig3
import jobs
import stats

sys.path.insert(0, os.path.dirname(stats.RESULTS))
import mhrl  # noqa: E402

A, B = "aaaaaaaaaaaa", "bbbbbbbbbbbb"
SUCCESS = {"flat": [0.10, 0.12, 0.08], "hier_reg0": [0.30, 0.45, 0.20], "hier_reg1": [0.60, 0.70, 0.65]}


@pytest.fixture
def logs(tmp_path, monkeypatch):
    """Writes results/fig3/<task>/<method>/seed<k>.csv under tmp_path as runs do (no jobs file: every log
    counts as finished), 3 epochs each, with one success rate per run."""
    for module in (jobs, stats, fig3):
        monkeypatch.setattr(module, "RESULTS", str(tmp_path))
    monkeypatch.setattr(stats, "REPS", 100)
    monkeypatch.setattr(fig3, "FIGURE", str(tmp_path / "fig3.png"))
    monkeypatch.setattr(fig3, "AGGREGATE_FIGURE", str(tmp_path / "aggregate.png"))
    jobs.results_jobs.cache_clear()

    def write(task: str, method: str, seed: int, success: float, code: str = A, precision: str = "bf16") -> None:
        rows = [{"epoch": e, "env_steps": e * 50000, "updates": e * 2000, "success_rate": success,
                 "wall_seconds": e * 300.0, "precision": precision, "code_sha256": code} for e in range(1, 4)]
        mhrl.write_csv(str(tmp_path / task / method / f"seed{seed}.csv"), rows)

    def write_task(task: str, **changes) -> None:
        for method, scores in SUCCESS.items():
            for seed, success in enumerate(scores):
                write(task, method, seed, success, **changes)
    yield write, write_task
    jobs.results_jobs.cache_clear()


def rows_of(lines: list[str], title: str) -> list[str]:
    return [line for line in lines if line.startswith(f"| {title} |")]


def test_the_table_gives_each_method_its_interval_and_verdicts_and_says_what_has_not_run(logs):
    write, write_task = logs
    write_task("fig3/fetchpush")
    lines = fig3.table()
    push = rows_of(lines, "FetchPush")
    assert len(push) == 3 and all("150k steps, 6k updates (3 epochs)" in row for row in push)
    flat, reg0, reg1 = push
    assert "| 0.100 [" in flat and flat.endswith("| — | — | holds |")  # above FetchPush's chance, 0.055
    assert reg1.endswith("| holds | holds |") and "1.000 [1.000, 1.000]" in reg1
    assert rows_of(lines, "FetchSlide") == ["| FetchSlide | — | — | 0 | — | — | not run yet | — | — | — |"]
    assert "| 3 | 0.600, 0.700, 0.650 | bf16 |" in reg1


def test_one_comparison_has_one_interval_in_the_fig3_table_and_in_the_claims_table_whichever_runs_first(
        logs, tmp_path, monkeypatch):
    """The same task, methods and scores give the same IQM interval and P(X > flat) in both scripts, in
    either order: each bootstrap is seeded by its comparison, not by what was resampled before it."""
    write, _ = logs
    five = {"flat": [0.127, 0.137, 0.077, 0.093, 0.123], "hier_reg0": [0.640, 0.607, 0.080, 0.837, 0.727],
            "hier_reg1": [0.740, 0.960, 0.353, 0.767, 0.937]}  # FetchPush's final scores: 5 seeds, so that
    for method, scores in five.items():                          # an interval depends on its resamples
        for seed, success in enumerate(scores):
            write("fig3/fetchpush", method, seed, success)
    (fig3_folder := tmp_path / "fig3").mkdir(exist_ok=True)  # the claims table reads the env from the jobs
    (fig3_folder / "jobs.txt").write_text("".join(fig3.job_line("fig3/fetchpush", m, k, 3) + "\n"
                                                  for m in five for k in range(5)))
    jobs.results_jobs.cache_clear()
    monkeypatch.setattr(stats, "REPS", 300)
    claim = next(c for c in stats.CLAIMS if "underperforms" in c.text)
    monkeypatch.setattr(stats, "CLAIMS", [stats.Claim(claim.text, [x for x in claim.comparisons
                                                                   if x.experiment == "fig3/fetchpush"])])
    claims_first = stats.claims_table(stats.EQUIVALENCES)
    table = fig3.table()
    claims_last = stats.claims_table(stats.EQUIVALENCES)
    assert claims_first == claims_last
    flat, reg0, _ = rows_of(table, "FetchPush")
    claim = next(line for line in claims_last if "(`fig3/fetchpush`): Hierarchy (λ=0) > Flat" in line)
    x, y, paired, p = claim.split(" | ")[2:6]
    assert (x, y, p) == (reg0.split(" | ")[6], flat.split(" | ")[6], reg0.split(" | ")[7])
    # Beside the unpaired interval, X - Y seed by seed (the seeds share their evaluation episodes).
    assert paired == ", ".join(f"{k}: {a - b:+.2f}" for k, (a, b) in enumerate(zip(five["hier_reg0"], five["flat"])))
    assert x != y and "[0.080," not in x  # five seeds: not simply the worst to the best seed


def test_a_method_with_fewer_than_three_seeds_is_pending(logs):
    write, _ = logs
    for seed in range(3):
        write("fig3/fetchpush", "flat", seed, 0.1)
    write("fig3/fetchpush", "hier_reg1", 0, 0.9)
    reg1 = rows_of(fig3.table(), "FetchPush")[-1]
    assert "pending (1 of 3 seeds)" in reg1 and reg1.endswith("| pending | pending |")
    assert "not run yet" in rows_of(fig3.table(), "FetchPush")[1]  # hier_reg0


def test_runs_of_different_code_or_of_different_precision_are_not_compared(logs):
    write, write_task = logs
    write_task("fig3/fetchpush")
    write("fig3/fetchpush", "flat", 0, 0.1, code=B)
    assert "refused: runs of different code" in rows_of(fig3.table(), "FetchPush")[0]
    write("fig3/fetchpush", "flat", 0, 0.1, precision="fp32")
    assert "refused: runs of different precision" in rows_of(fig3.table(), "FetchPush")[0]


def test_the_aggregate_waits_for_two_tasks_then_gives_the_iqm_across_tasks_and_p_of_improvement(logs):
    write, write_task = logs
    write_task("fig3/fetchpush")
    lines, scores = fig3.aggregate()
    assert not scores and "0 so far" not in lines[0] and "1 so far" in lines[0]
    write_task("fig3/pointmaze")
    lines, scores = fig3.aggregate()
    assert scores["flat"].shape == (3, 2)  # 3 runs on each of 2 tasks
    reg1 = next(line for line in lines if line.startswith("| Hierarchy + Reg."))
    assert reg1.endswith("| 1.000 [1.000, 1.000] |")  # every λ=1 run beats every flat run on both tasks
    assert os.path.getsize(fig3.plot_curves()) > 0 and os.path.getsize(fig3.plot_aggregate(scores)) > 0
    write("fig3/pointmaze", "flat", 1, 0.1, code=B)
    lines, scores = fig3.aggregate()
    assert not scores and "refused: runs of different code" in lines[0]


def test_a_task_with_more_seeds_than_another_enters_the_aggregate_with_its_first_seeds_and_the_text_says_so(logs):
    write, write_task = logs
    write_task("fig3/fetchpush")
    write_task("fig3/pointmaze")
    for seed in (3, 4):
        for method in SUCCESS:
            write("fig3/fetchpush", method, seed, 0.99)
    lines, scores = fig3.aggregate()
    assert scores["flat"].shape == (3, 2) and "3 runs per task and method, its first 3 seeds" in lines[0]
    assert sorted(scores["flat"][:, 0]) == pytest.approx(sorted(SUCCESS["flat"]))  # seeds 3-4 (0.99) are not in it
    lines, scores = fig3.aggregate(over=["fig3/pointmaze", "fig3/fetchpush", "fig3/pointmaze"])
    assert scores["flat"].shape == (3, 2) and "(FetchPush, PointMaze" in lines[0]  # each task once, in TASKS order
    lines, scores = fig3.aggregate(over=["fig3/fetchpush"])  # one task: the aggregate waits for a second
    assert not scores and "1 so far" in lines[0]


def test_the_figure_leaves_out_a_method_whose_seeds_ran_different_code_and_says_so(logs, capsys):
    write, write_task = logs
    write_task("fig3/fetchpush")
    write("fig3/fetchpush", "hier_reg0", 2, 0.2, code=B)
    assert fig3.plot_curves().startswith(fig3.RESULTS)
    err = capsys.readouterr().err
    assert "fig3/fetchpush hier_reg0: refused: runs of different code" in err and "flat" not in err


def test_a_pilot_leaves_chance_at_the_first_of_two_evaluations_in_a_row_clear_of_it_and_sets_the_follow_up(
        logs, tmp_path):
    def write_curve(task: str, method: str, success: list[float]) -> None:
        rows = [{"epoch": e, "env_steps": e * 50000, "updates": e * 2000, "success_rate": x,
                 "wall_seconds": e * 420.0, "precision": "bf16", "code_sha256": A} for e, x in enumerate(success, 1)]
        mhrl.write_csv(str(tmp_path / task / method / "seed0.csv"), rows)
    # PickAndPlace, chance 0.025: 0.08 at epoch 2 alone is a lucky one; 0.075 and up from epoch 5 is not
    write_curve("fig3/pickandplace", "hier_reg1", [0.02, 0.08, 0.03, 0.02, 0.075, 0.09, 0.2, 0.3])
    write_curve("fig3/pickandplace", "flat", [0.02, 0.03, 0.03, 0.04, 0.03, 0.02, 0.03, 0.05])
    write_curve("fig3/slide", "hier_reg1", [0.0, 0.01, 0.04, 0.06])  # never two in a row
    lines = fig3.pilots()
    pick_flat, pick_hier = rows_of(lines, "FetchPickAndPlace")  # in the order of every table
    assert pick_hier.endswith("| 7.0 | epoch 5 | 9 |") and "Hierarchy + Reg." in pick_hier
    assert "| 0.02, 0.03, 0.03, 0.04, 0.03, 0.02, 0.03, 0.05 | 7.0 |  |  |" in pick_flat
    assert rows_of(lines, "FetchSlide")[0].endswith("| not by epoch 4 (the last) | — |")
    assert rows_of(lines, "HandManipulateEggRotate") == ["| HandManipulateEggRotate | 0 | — | not run yet | — | — | — |"]
    assert fig3.left_chance([0.05, 0.05], 0.0) == 1 and fig3.left_chance([0.049, 0.05], 0.0) is None


def test_the_follow_up_lines_are_the_pilots_lines_for_other_seeds_and_methods_and_put_pick_and_slide_lambda0_last(
        logs, tmp_path, monkeypatch):
    for line in open(os.path.join(os.path.dirname(fig3.__file__), "fig3", "jobs.txt")):  # the real pilots' lines
        if any(line.startswith(f"{task.removeprefix('fig3/')}/") for task in fig3.PILOTS):
            log, flags = line.split(" ", 1)
            task, method, seed = log.rsplit("/", 2)
            epochs = int(flags.split("--epochs ")[1].split()[0])
            assert fig3.job_line(f"fig3/{task}", method, int(seed[4:-4]), epochs) == line.strip()
    (tmp_path / "fig3").mkdir()
    (tmp_path / "fig3" / "jobs.txt").write_text(  # pilots of 16 epochs, EggRotate's of 4
        "".join(fig3.job_line(t, m, 0, n) + "\n" for t, n in [("fig3/pickandplace", 16), ("fig3/slide", 16),
                                                            ("fig3/eggrotate", 4)] for m in ("hier_reg1", "flat")))
    jobs.results_jobs.cache_clear()
    curves = {"fig3/pickandplace": [0.0, 0.1, 0.1], "fig3/slide": [0.0, 0.01, 0.0], "fig3/eggrotate": [0.2, 0.3, 0.3]}
    for task, success in curves.items():  # 3 epochs a pilot: as if finished
        for method in ("flat", "hier_reg1"):
            rows = [{"epoch": e, "success_rate": x, "wall_seconds": 60.0 * e, "code_sha256": A}
                    for e, x in enumerate(success if method == "hier_reg1" else [0.0] * 3, 1)]
            mhrl.write_csv(str(tmp_path / task / method / "seed0.csv"), rows)
    monkeypatch.setattr(jobs, "finished_log", lambda log: True)
    monkeypatch.setattr(stats, "finished_log", lambda log: True)
    lines = fig3.follow_up_jobs()
    assert lines[0] == "# fig3/pickandplace: its pilot's hierarchy left chance at epoch 2, so 6 epochs"
    assert lines[1:5] == [fig3.job_line("fig3/pickandplace", m, k, 6) for k in (1, 2) for m in ("flat", "hier_reg1")]
    assert "# fig3/slide: the pilot's hierarchy did not leave chance; no seeds follow" in lines
    egg = lines.index("# fig3/eggrotate: its pilot's hierarchy left chance at epoch 1, so 5 epochs")
    assert lines[egg + 5: egg + 8] == [fig3.job_line("fig3/eggrotate", "hier_reg0", k, 5) for k in range(3)]
    assert lines[-3:] == [fig3.job_line("fig3/pickandplace", "hier_reg0", k, 6) for k in range(3)]  # last
    assert [line for line in lines if "give it --epochs" in line] == [  # only EggRotate's pilots are shorter
        f"# eggrotate/{m}/seed0.csv: give it --epochs 5 (it resumes from its checkpoint)" for m in ("flat", "hier_reg1")]


def test_a_pilot_longer_than_its_follow_ups_is_scored_at_their_length_and_drawn_and_reported_whole(
        logs, tmp_path, monkeypatch):
    def write_curve(method: str, seed: int, success: list[float]) -> None:
        rows = [{"epoch": e, "env_steps": e * 50000, "updates": e * 2000, "success_rate": x,
                 "wall_seconds": e * 420.0, "precision": "bf16", "code_sha256": A} for e, x in enumerate(success, 1)]
        mhrl.write_csv(str(tmp_path / "fig3/pickandplace" / method / f"seed{seed}.csv"), rows)
    write_curve("hier_reg1", 0, [0.02, 0.1, 0.2, 0.3, 0.9, 0.9])  # the pilot, 6 epochs
    write_curve("flat", 0, [0.02] * 6)
    for seed in (1, 2):  # the seeds after it, 3 epochs
        write_curve("hier_reg1", seed, [0.02, 0.1, 0.2])
        write_curve("flat", seed, [0.02] * 3)
    for seed in range(3):
        write_curve("hier_reg0", seed, [0.02, 0.05, 0.1])
    reg1 = rows_of(fig3.table(), "FetchPickAndPlace")[2]
    assert "(3 epochs)" in reg1 and "| 0.107, 0.107, 0.107 |" in reg1  # epochs 1-3: not the pilot's 0.9 after
    assert "| 0.02, 0.10, 0.20, 0.30, 0.90, 0.90 |" in rows_of(fig3.pilots(), "FetchPickAndPlace")[1]

    import matplotlib.pyplot as plt
    kept = []
    monkeypatch.setattr(plt, "close", kept.append)
    fig3.plot_curves()
    by_steps = kept[0].axes[0]  # FetchPickAndPlace's env-steps panel
    dashed = [line for line in by_steps.get_lines() if line.get_linestyle() == "--"]
    assert len(dashed) == 2  # flat's and λ=1's pilots
    assert [list(line.get_xdata()) for line in dashed] == [[150000, 200000, 250000, 300000]] * 2
    assert list(dashed[1].get_ydata()) == [0.2, 0.3, 0.9, 0.9]
    solid = [line for line in by_steps.get_lines() if line.get_linestyle() == "-" and len(line.get_xdata()) > 1]
    assert all(len(line.get_xdata()) == 3 for line in solid)
