"""results/stats.py: the verdict rule of results/README.md and what rliable's estimates mean with 3 seeds."""
from __future__ import annotations

import os

import numpy as np

import stats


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
    for claim in stats.CLAIMS:
        for c in claim.comparisons:
            folder = os.path.join(stats.RESULTS, c.experiment)
            assert stats.env_of(folder) in stats.CHANCE
            for method in {c.x, c.y} - {"chance"}:
                runs = stats.method_logs(folder)[method]
                assert len(runs) == 3 and stats.common_length(runs) >= stats.LAST_EPOCHS
