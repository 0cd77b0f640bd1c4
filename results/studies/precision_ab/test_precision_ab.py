"""precision_ab.py on made-up logs: it compares fp32 and bf16 runs of one code only, and marks
logs older than the provenance column (results/README.md, "Provenance"); bf16_rounding.py on this CPU."""
from __future__ import annotations

import os
import sys

import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.dirname(os.path.dirname(HERE))
sys.path[:0] = [HERE, RESULTS, os.path.dirname(RESULTS)]
import jobs  # noqa: E402
import mhrl  # noqa: E402  (its write_csv writes the logs, as a run does)
import bf16_rounding  # noqa: E402
import precision_ab  # noqa: E402
import stats  # noqa: E402
from test_stats import equivalences  # noqa: E402  (an equivalences file of made-up hash pairs)

A, B = "aaaaaaaaaaaa", "bbbbbbbbbbbb"
TASK = "pointmaze_hier_small"


@pytest.fixture
def pairs(tmp_path, monkeypatch):
    """The function that writes the fp32 and bf16 logs of a task's 3 seeds under tmp_path/precision_ab (no
    jobs file: every log counts as finished), 3 epochs each, with one success rate per precision and the
    code_sha256 of each precision's rows (None: logs older than the column). precision_ab.png goes to tmp_path."""
    monkeypatch.setattr(jobs, "RESULTS", str(tmp_path))
    monkeypatch.setattr(stats, "RESULTS", str(tmp_path))
    monkeypatch.setattr(precision_ab, "HERE", str(tmp_path / "precision_ab"))
    monkeypatch.setattr(precision_ab, "FIGURE", str(tmp_path / "precision_ab.png"))
    monkeypatch.setattr(stats, "REPS", 100)
    jobs.results_jobs.cache_clear()

    def write_pairs(task: str, fp32_code: str | None, bf16_code: str | None) -> None:
        for precision, success, code in [("fp32", 0.5, fp32_code), ("bf16", 0.1, bf16_code)]:
            for seed in range(3):
                rows = [{"epoch": e, "env_steps": e * 1000, "updates": e * 100, "update_seconds": 10.0,
                         "success_rate": success, "wall_seconds": e * 60.0}
                        | ({"code_sha256": code} if code else {}) for e in range(1, 4)]
                mhrl.write_csv(str(tmp_path / "precision_ab" / task / precision / f"seed{seed}.csv"), rows)
    yield write_pairs
    jobs.results_jobs.cache_clear()


def rows_of(printed: str, task: str) -> list[str]:
    return [line for line in printed.splitlines() if line.startswith(f"| {precision_ab.TASKS[task]} |")]


def test_fp32_and_bf16_runs_of_different_unlisted_code_are_not_compared_and_the_refusal_names_both(
        pairs, tmp_path, capsys):
    pairs(TASK, A, B)
    precision_ab.main(equivalences(tmp_path))
    title = precision_ab.TASKS[TASK]
    assert rows_of(capsys.readouterr().out, TASK) == [
        f"| {title} | {score} | — | — | — | refused: runs of different code ({A} vs {B}) | — |"
        for score in ["mean over epochs", "last epoch"]]
    assert os.path.getsize(tmp_path / "precision_ab.png") > 0


def test_fp32_and_bf16_runs_of_code_that_results_equivalences_joins_are_compared(pairs, tmp_path, capsys):
    pairs(TASK, A, B)
    precision_ab.main(equivalences(tmp_path))
    assert all("refused" in row for row in rows_of(capsys.readouterr().out, TASK))
    precision_ab.main(equivalences(tmp_path, f"{A} {B}"))
    rows = rows_of(capsys.readouterr().out, TASK)
    # bf16 0.1 against fp32 0.5 on every seed: "bf16 learns worse" holds, with the per-seed differences.
    assert [row.split(" | ")[2:6] for row in rows] == [["0.500 [0.500, 0.500]", "0.100 [0.100, 0.100]",
                                                        "-0.40, -0.40, -0.40", "holds"]] * 2


def test_logs_older_than_the_provenance_column_are_compared_and_their_verdicts_marked_with_one_note(
        pairs, tmp_path, capsys):
    for task in precision_ab.TASKS:
        pairs(task, None, None)
    precision_ab.main(equivalences(tmp_path))
    printed = capsys.readouterr().out
    for task in precision_ab.TASKS:
        assert [row.split(" | ")[5] for row in rows_of(printed, task)] == ["holds †", "holds †"]
    assert printed.count(stats.UNRECORDED_NOTE) == 1 and printed.endswith(f"\n\n{stats.UNRECORDED_NOTE}\n")


def test_this_cpus_bf16_products_are_the_exact_products_rounded_once_up_to_fp32_accumulation():
    """mhrl's bf16 products here (AMX, AVX512-BF16 or emulated) round as fp32-accumulating dot
    products do; a product accumulated in bf16 would not pass, so the check can tell them apart."""
    assert bf16_rounding.round_to_bf16(np.array([1 + 2 ** -8, 1 + 3 * 2 ** -8, 1 + 2 ** -8 * 1.01])).tolist() == \
        [1.0, 1 + 4 * 2 ** -8, 1 + 2 ** -7]  # halves to even, else to nearest: bf16 keeps 8 significant bits
    *products, contrast = bf16_rounding.measure()
    for what, equal, largest, within in products:
        assert within == 1.0, what
        assert equal > 0.999, what
    assert contrast[1] < 0.5 and contrast[3] < 0.5
