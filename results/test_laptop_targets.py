"""results/laptop_targets.py on made-up logs: which evaluation counts, and what the table says."""
import os
import sys

import pytest

pytest.importorskip("rliable")
HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.dirname(HERE)]
import laptop_targets  # noqa: E402
import mhrl  # noqa: E402  (its write_csv writes the logs, as a run does)
import stats  # noqa: E402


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


def test_a_reader_that_stops_reading_ends_a_report_script_quietly():
    """`python results/laptop_targets.py | head -1`: the script ends by SIGPIPE, as Unix tools do,
    with no BrokenPipeError traceback (every report script of results/ resets SIGPIPE alike)."""
    import signal
    import subprocess
    run = subprocess.Popen([sys.executable, os.path.join(HERE, "laptop_targets.py")],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    run.stdout.readline()
    run.stdout.close()  # as head does after its line
    _, err = run.communicate(timeout=120)
    assert run.returncode in (0, -signal.SIGPIPE) and b"Traceback" not in err, err.decode()
