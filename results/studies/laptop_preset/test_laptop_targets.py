"""laptop_targets.py on made-up logs: which evaluation counts, what the table says, and that it pools and
compares runs of one code only (results/README.md, "Provenance")."""
import os
import sys

import pytest

pytest.importorskip("rliable")
HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.dirname(os.path.dirname(HERE))
sys.path[:0] = [HERE, RESULTS, os.path.dirname(RESULTS)]
import jobs  # noqa: E402
import laptop_targets  # noqa: E402
import mhrl  # noqa: E402  (its write_csv writes the logs, as a run does)
import stats  # noqa: E402
from test_stats import equivalences  # an equivalences file of made-up hash pairs


def test_a_run_scores_its_last_evaluation_within_30_minutes_and_the_table_judges_the_mean(tmp_path):
    for seed, late in enumerate([0.9, 0.7, 0.8]):
        # --minutes 30 stops at the first epoch end after 30 min: that last row (success 1.0) must not count.
        mhrl.write_csv(tmp_path / "hier_reg1" / f"seed{seed}.csv",
                       [{"epoch": 1, "env_steps": 1000, "success_rate": 0.1, "wall_seconds": 900},
                        {"epoch": 2, "env_steps": 2000, "success_rate": late, "wall_seconds": 1790},
                        {"epoch": 3, "env_steps": 3000, "success_rate": 1.0, "wall_seconds": 1850}])
        mhrl.write_csv(tmp_path / "flat" / f"seed{seed}.csv",
                       [{"epoch": 1, "env_steps": 1000, "success_rate": 0.05 + 0.01 * seed, "wall_seconds": 1700}])
    assert laptop_targets.score(stats.read_log(tmp_path / "hier_reg1" / "seed0.csv")) == (0.9, 1790 / 60, 2000)
    assert laptop_targets.score(stats.read_log(tmp_path / "flat" / "seed0.csv"), minutes=10) is None
    text = "\n".join(laptop_targets.table(str(tmp_path)))
    hier = next(line for line in text.splitlines() if line.startswith(f"| {stats.label('hier_reg1')} |"))
    flat = next(line for line in text.splitlines() if line.startswith(f"| {stats.label('flat')} |"))
    assert "| 0.800 |" in hier and "| stretch met |" in hier and "0.90 (29.8 min, 2k steps)" in hier
    assert hier.endswith("| 0.90 / 0.90, 0.70 / 0.70, 0.80 / 0.80 |")  # minutes 20-30 hold one evaluation each
    assert "| not met |" in flat and flat.endswith("| 0.05 / 0.05, 0.06 / 0.06, 0.07 / 0.07 |")
    assert "'Hierarchy > flat' within 30 minutes (the rule of results/README.md): **holds**" in text


A, B = "aaaaaaaaaaaa", "bbbbbbbbbbbb"
VERDICT = "'Hierarchy > flat' within 30 minutes (the rule of results/README.md): "


@pytest.fixture
def targets(tmp_path, monkeypatch):
    """The function that writes a 30-minute run's log under tmp_path/laptop_pointmaze (no jobs file: every
    log counts as finished) with one success rate, and code_sha256 `code` (None: a log older than the column)."""
    monkeypatch.setattr(jobs, "RESULTS", str(tmp_path))
    monkeypatch.setattr(stats, "RESULTS", str(tmp_path))
    monkeypatch.setattr(stats, "REPS", 100)
    jobs.results_jobs.cache_clear()

    def write_log(method: str, seed: int, success: float, code: str | None) -> None:
        rows = [{"epoch": e, "env_steps": e * 1000, "success_rate": success, "wall_seconds": e * 600.0}
                | ({"code_sha256": code} if code else {}) for e in range(1, 4)]
        mhrl.write_csv(tmp_path / "laptop_pointmaze" / method / f"seed{seed}.csv", rows)
    yield write_log
    jobs.results_jobs.cache_clear()


def row_of(lines: list[str], method: str) -> str:
    return next(line for line in lines if line.startswith(f"| {stats.label(method)} |"))


def test_runs_of_different_unlisted_code_are_neither_pooled_nor_compared_and_the_refusal_names_both(targets, tmp_path):
    for seed in range(3):
        targets("hier_reg1", seed, 0.9, A)
        targets("flat", seed, 0.1, B)
        targets("flat_capable", seed, 0.3, [A, B, A][seed])
    lines = laptop_targets.table(str(tmp_path / "laptop_pointmaze"), equivalences(tmp_path))
    assert lines[-1] == f"\n{VERDICT}**refused: runs of different code ({A} vs {B})**"
    assert "| 0.100 | 0.100 [0.100, 0.100] | not met |" in row_of(lines, "flat")  # one code: pooled, unmarked
    # A method's own seeds of two codes: the per-seed scores stand, their mean, IQM and target do not.
    capable = row_of(lines, "flat_capable")
    assert capable.startswith(f"| {stats.label('flat_capable')} | 3 | 0.30 (30.0 min, 3k steps), 0.30 ")
    assert f"| — | refused: runs of different code ({A} vs {B}) | — |" in capable


def test_runs_of_code_that_results_equivalences_joins_are_compared(targets, tmp_path):
    for seed in range(3):
        targets("hier_reg1", seed, 0.9, A)
        targets("flat", seed, 0.1, B)
    folder = str(tmp_path / "laptop_pointmaze")
    assert "refused" in laptop_targets.table(folder, equivalences(tmp_path))[-1]
    lines = laptop_targets.table(folder, equivalences(tmp_path, f"{A} {B}"))
    assert lines[-1] == f"\n{VERDICT}**holds**" and "refused" not in "".join(lines)


def test_logs_older_than_the_provenance_column_are_scored_and_their_iqm_and_verdict_marked(targets, tmp_path):
    for seed in range(3):
        targets("hier_reg1", seed, 0.9, None)
        targets("flat", seed, 0.1, None)
    lines = laptop_targets.table(str(tmp_path / "laptop_pointmaze"), equivalences(tmp_path))
    assert "| 0.900 | 0.900 [0.900, 0.900] † | stretch met |" in row_of(lines, "hier_reg1")
    assert "| 0.100 | 0.100 [0.100, 0.100] † | not met |" in row_of(lines, "flat")
    assert lines[-3:] == [f"\n{VERDICT}**holds** †", "", stats.UNRECORDED_NOTE]
    assert sum(stats.UNRECORDED_NOTE in line for line in lines) == 1


def test_a_reader_that_stops_reading_ends_a_report_script_quietly():
    """`python results/studies/laptop_preset/laptop_targets.py | head -1`: the script ends by SIGPIPE, as
    Unix tools do, with no BrokenPipeError traceback (every report script of results/ resets SIGPIPE alike)."""
    import signal
    import subprocess
    run = subprocess.Popen([sys.executable, os.path.join(HERE, "laptop_targets.py")],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    run.stdout.readline()
    run.stdout.close()  # as head does after its line
    _, err = run.communicate(timeout=120)
    assert run.returncode in (0, -signal.SIGPIPE) and b"Traceback" not in err, err.decode()
