"""results/stats.py: the verdict rule of results/README.md and what rliable's estimates mean with 3 seeds."""
from __future__ import annotations

import os
import sys

import numpy as np

import jobs
import stats

sys.path.insert(0, os.path.dirname(stats.RESULTS))
import mhrl  # noqa: E402  (its write_csv writes the logs, as a run does)


def test_verdict_is_holds_or_does_not_hold_only_when_the_intervals_separate():
    assert stats.verdict(">", (0.3, 0.5), (0.1, 0.2)) == "holds"
    assert stats.verdict(">", (0.1, 0.2), (0.3, 0.5)) == "does not hold"
    assert stats.verdict(">", (0.1, 0.3), (0.2, 0.5)) == "inconclusive"
    assert stats.verdict(">", (1 / 30, 0.1), (0.0, 0.1 / 3)) == "inconclusive"  # touching, up to float rounding


def test_a_claim_of_no_difference_can_be_refuted_but_not_confirmed():
    assert stats.verdict("=", (0.3, 0.5), (0.1, 0.2)) == "does not hold"
    assert stats.verdict("=", (0.1, 0.2), (0.3, 0.5)) == "does not hold"
    assert stats.verdict("=", (0.1, 0.3), (0.2, 0.5)) == "inconclusive"


def test_with_three_seeds_the_iqm_is_the_mean_and_its_95_interval_spans_worst_to_best_seed():
    # Trimming 25% of 3 runs removes none; each all-one-seed resample has probability 1/27 > 2.5%.
    iqm, low, high = stats.iqm_interval(np.array([0.1, 0.4, 0.2]))
    assert np.isclose(iqm, 0.7 / 3) and np.isclose(low, 0.1) and np.isclose(high, 0.4)


def test_probability_of_improvement_is_one_when_every_run_is_better_and_counts_ties_half():
    assert stats.improvement_probability(np.array([0.5, 0.6, 0.7]), np.array([0.1, 0.2, 0.3]))[0] == 1.0
    assert stats.improvement_probability(np.array([0.2, 0.2, 0.2]), np.array([0.2, 0.2, 0.2]))[0] == 0.5


def test_every_method_a_claim_compares_has_committed_logs_and_every_experiment_a_chance_level():
    """Three finished seeds each side, or, for a study still running, three seeds in a jobs file."""
    for claim in stats.CLAIMS:
        for c in claim.comparisons:
            folder = os.path.join(stats.RESULTS, c.experiment)
            assert stats.env_of(folder) in stats.CHANCE
            for method in {c.x, c.y} - {"chance"}:
                runs = stats.method_logs(folder).get(method, [])
                if len(runs) < stats.SEEDS_FOR_A_VERDICT:
                    planned = [log for log in jobs.results_jobs()
                               if os.path.dirname(log) == os.path.realpath(os.path.join(folder, method))]
                    assert len(planned) >= stats.SEEDS_FOR_A_VERDICT, (c.experiment, method)
                else:
                    assert len(runs) == 3 and stats.common_length(runs) >= stats.LAST_EPOCHS


def test_a_log_whose_job_has_not_finished_is_not_scored_and_its_comparisons_are_pending(tmp_path, monkeypatch):
    monkeypatch.setattr(jobs, "RESULTS", str(tmp_path))
    monkeypatch.setattr(stats, "RESULTS", str(tmp_path))
    jobs.results_jobs.cache_clear()
    lines = [f"exp/{m}/seed{k}.csv --env FetchPush-v4 --epochs 3 --seed {k}" for m in ("flat", "hier") for k in range(3)]
    (tmp_path / "jobs_exp.txt").write_text("# a study\n" + "\n".join(lines) + "\n")

    def write_log(method: str, seed: int, epochs: int, success: float) -> None:
        mhrl.write_csv(tmp_path / "exp" / method / f"seed{seed}.csv",
                       [{"epoch": e, "env_steps": e * 50000, "success_rate": success, "wall_seconds": e * 60.0}
                        for e in range(1, epochs + 1)])
    for seed in range(3):
        write_log("flat", seed, 3, 0.1)
    write_log("hier", 0, 3, 0.5)
    write_log("hier", 1, 2, 0.9)  # still running: 2 of its 3 epochs
    try:
        folder = str(tmp_path / "exp")
        logs = stats.method_logs(folder)
        assert [len(logs[m]) for m in ("flat", "hier")] == [3, 1]
        assert stats.progress(folder) == (4, 6)
        # The finished flat runs are not cut to the unfinished run's 2 epochs.
        assert stats.common_length(stats.experiment_logs(folder)["flat"]) == 3
        monkeypatch.setattr(stats, "CLAIMS", [stats.Claim("hier beats flat", [
            stats.Comparison("exp", "hier", ">", "flat"), stats.Comparison("exp", "flat", ">", "chance")])])
        table = stats.claims_table()
        assert table[2].endswith("| — | **pending** |") and "1 of 3 seeds finished" in table[2]
        assert table[3].endswith("| **holds** |")  # 0.1 against chance 0.055, three seeds
        write_log("hier", 1, 3, 0.9)
        write_log("hier", 2, 3, 0.7)
        assert stats.claims_table()[2].endswith("| **holds** |")
    finally:
        jobs.results_jobs.cache_clear()


def test_an_empty_entry_is_nan_a_hash_stays_text_and_scores_skip_the_epochs_a_column_is_empty(tmp_path):
    """success_rate_flat_acting runs every --flat-acting-every epochs: its empty entries are NaN, and a
    run's score over the last epochs averages the entries that are there. A hash of digits stays text."""
    log = tmp_path / "seed0.csv"
    mhrl.write_csv(str(log), [{"epoch": e, "success_rate": s, "success_rate_flat_acting": f, "code_sha256": "123456789012"}
                              for e, s, f in [(1, 0.1, ""), (2, 0.2, 0.05), (3, 0.3, ""), (4, 0.4, 0.15)]])
    run = stats.read_log(str(log))
    assert np.isnan(run["success_rate_flat_acting"][[0, 2]]).all() and run["code_sha256"][0] == "123456789012"
    assert np.isclose(stats.final_scores([run], "success_rate_flat_acting")[0], 0.1)  # epochs 2-4: 0.05, 0.15
    assert np.isclose(stats.final_scores([run])[0], 0.3)
