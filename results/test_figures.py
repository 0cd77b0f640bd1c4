"""results/figures.py: an ablation figure draws its runs beside Figure 3's, at the length they all
reached, and its report gives only its own claims."""
from __future__ import annotations

import os
import sys

import pytest

import figures
import jobs
import stats

sys.path.insert(0, os.path.dirname(stats.RESULTS))
import mhrl  # noqa: E402

A, B = "aaaaaaaaaaaa", "bbbbbbbbbbbb"


@pytest.fixture
def write(tmp_path, monkeypatch):
    """Jobs files for fig3/fetchpush (flat, hier_reg1) and fig13 (hier_concat, flat_concat), 3 seeds
    each, and the function that writes a log as a run does."""
    for module in (jobs, stats, figures):
        monkeypatch.setattr(module, "RESULTS", str(tmp_path))
    monkeypatch.setattr(stats, "REPS", 100)
    for folder, methods in [("fig3", ["fetchpush/flat", "fetchpush/hier_reg1"]), ("fig13", ["hier_concat", "flat_concat"])]:
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "jobs.txt").write_text("".join(
            f"{m}/seed{k}.csv --env FetchPush-v4 --epochs 4 --seed {k}\n" for m in methods for k in range(3)))
    jobs.results_jobs.cache_clear()

    def write_log(experiment: str, method: str, seed: int, success: float, epochs: int = 4, code: str = A) -> None:
        rows = [{"epoch": e, "env_steps": e * 50000, "updates": e * 2000, "success_rate": success * e / epochs,
                 "wall_seconds": e * 300.0, "precision": "bf16", "code_sha256": code} for e in range(1, epochs + 1)]
        mhrl.write_csv(str(tmp_path / experiment / method / f"seed{seed}.csv"), rows)
    yield write_log
    jobs.results_jobs.cache_clear()


def test_a_figure_without_runs_of_its_own_draws_nothing_though_figure_3_has_runs(write):
    for seed in range(3):
        write("fig3/fetchpush", "hier_reg1", seed, 0.8)
    assert figures.plot("fig13") is None
    assert "(0 of 6 runs finished)" in figures.report("fig13")[0]


def test_the_figure_cuts_every_curve_to_the_epochs_all_reached_and_scores_each_seed(write, monkeypatch):
    import matplotlib.pyplot as plt
    kept = []
    monkeypatch.setattr(plt, "close", kept.append)
    for seed in range(3):
        write("fig3/fetchpush", "hier_reg1", seed, 0.9, epochs=6)  # longer than the figure's own runs
        write("fig3/fetchpush", "flat", seed, 0.1, epochs=6)
        write("fig13", "hier_concat", seed, 0.06)
    write("fig13", "flat_concat", 0, 0.3, epochs=3)  # unfinished (3 of its 4 epochs): not drawn
    assert figures.plot("fig13").endswith(os.path.join("fig13", "fig13.png"))
    curves, finals = kept[0].axes
    drawn = [line for line in curves.get_lines() if len(line.get_xdata()) > 1 and line.get_linestyle() == "-"]
    assert [line.get_label() for line in drawn] == [
        "Hierarchy (λ=1), MRN critic (Fig. 3) (3 seeds)", "Hierarchy (λ=1), concat critic (3 seeds)",
        "Flat, MRN critic (Fig. 3) (3 seeds)"]
    assert all(list(line.get_xdata()) == [50000, 100000, 150000, 200000] for line in drawn)
    # Fig. 3's λ=1 at epoch 4 of its 6: 0.9 * 4/6 in every seed, not its final 0.9.
    assert drawn[0].get_ydata()[-1] == pytest.approx(0.6)
    assert len(finals.collections[0].get_offsets()) == 3  # one point per seed


def test_a_method_whose_seeds_ran_different_code_gets_no_curve_and_stderr_says_so(write, monkeypatch, capsys):
    import matplotlib.pyplot as plt
    kept = []
    monkeypatch.setattr(plt, "close", kept.append)
    for seed in range(3):
        write("fig13", "hier_concat", seed, 0.06, code=A if seed else B)
        write("fig13", "flat_concat", seed, 0.3)
    figures.plot("fig13")
    labels = [line.get_label() for line in kept[0].axes[0].get_lines()]
    assert not any("concat critic (" in label and "Hierarchy" in label for label in labels)
    assert "fig13 hier_concat: refused: runs of different code" in capsys.readouterr().err


def test_the_report_has_the_figures_table_and_only_its_own_claims_with_their_verdicts(write):
    for seed in range(3):
        write("fig3/fetchpush", "hier_reg1", seed, 0.9)
        write("fig13", "hier_concat", seed, 0.06)
        write("fig13", "flat_concat", seed, 0.3 + 0.05 * seed)
    lines = figures.report("fig13")
    assert "(6 of 6 runs finished)" in lines[0]
    assert any(line.startswith("| Flat, concat critic (`flat_concat`) | 3 |") for line in lines)
    claims = [line for line in lines if "(`fig13`)" in line]
    assert len(claims) == 3 and all(line.endswith("| **holds** |") for line in claims[:2])
    assert claims[2].endswith("| **pending** |")  # Figure 3's flat agent has no logs here
    assert not any("(`fig8`)" in line or "underperforms" in line for line in lines)
    assert claims[0].startswith("| Without MRN's metric") and claims[1].startswith("| 〃 |")


def test_a_figure_of_a_sub_folder_draws_there_and_times_a_baseline_by_its_epochs(write, tmp_path):
    """Fig. 12 has a folder per task: its FetchPush figure lives in fig12/fetchpush/, compares the
    method's Fig. 4 runs with HIRO's there, and times HIRO (no running clock, no update count in
    its log) by the sum of its epochs."""
    (tmp_path / "fig4").mkdir()
    (tmp_path / "fig4" / "jobs.txt").write_text("".join(
        f"hier_capable/seed{k}.csv --env FetchPush-v4 --epochs 4 --seed {k}\n" for k in range(3)))
    (tmp_path / "fig12").mkdir()
    (tmp_path / "fig12" / "jobs.txt").write_text("".join(
        f"fetchpush/{m}/seed{k}.csv results/baselines/hiro.py --env FetchPush-v4 --epochs 4 --seed {k}\n"
        for m in ["hiro_capable", "hiro_freeze_capable"] for k in range(3)))
    jobs.results_jobs.cache_clear()
    for seed in range(3):
        write("fig4", "hier_capable", seed, 0.9)
        rows = [{"epoch": e, "env_steps": e * 50000, "success_rate": 0.0, "epoch_seconds": 90.0,
                 "precision": "bf16", "code_sha256": B, "mhrl_sha256": A} for e in range(1, 5)]
        mhrl.write_csv(str(tmp_path / "fig12" / "fetchpush" / "hiro_capable" / f"seed{seed}.csv"), rows)
    assert figures.plot("fig12-fetchpush").endswith(os.path.join("fig12", "fetchpush", "fig12-fetchpush.png"))
    lines = figures.report("fig12-fetchpush")
    assert "(3 of 6 runs finished)" in lines[0]
    assert any(line.startswith("| HIRO, capable worker (`hiro_capable`) | 3 | 200,000 | — | 6.0 |") for line in lines)
    claims = [line for line in lines if "(`fig12/fetchpush`)" in line]
    assert len(claims) == 2 and claims[0].endswith("| **holds** |") and claims[1].endswith("| **pending** |")
    assert not any("(`fig12/pointmaze`)" in line for line in lines)
