"""edge_split.py: the study's rows measure what they say, and its report applies the rules."""
from __future__ import annotations

import hashlib
import math
import os
import signal
import subprocess
import sys

import numpy as np
import pytest

import edge_split

ROOT = edge_split.ROOT
TINY = ["--cycles", "2", "--episodes", "2", "--updates", "4", "--batch-size", "64", "--eval-episodes", "4",
        "--epochs", "1", "--hidden", "32", "--threads", "1", "--vector", "sync", "--precision", "fp32"]


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    folder = tmp_path_factory.mktemp("edge")
    paths = {}
    for agent, precision in [("hier", "fp32"), ("flat", "bf16")]:  # bf16: the column says what trained
        paths[agent] = str(folder / f"{agent}.pt")
        subprocess.run([sys.executable, os.path.join(ROOT, "mhrl.py"), "--env", "FetchPush-v4", "--agent", agent,
                        *TINY, "--precision", precision, "--save", paths[agent]], check=True, capture_output=True)
    return paths


def test_measure_gives_a_row_per_k_and_d_for_a_hierarchy_one_for_flat_and_k1_d0_is_evals_score(
        checkpoints, tmp_path, monkeypatch):
    monkeypatch.setattr(edge_split, "KS", [1, 5])
    monkeypatch.setattr(edge_split, "DS", [0, 3])
    monkeypatch.setattr(edge_split, "EVAL_EPISODES", 6)
    monkeypatch.setattr(edge_split, "TIMED_EPISODES", 1)
    table = tmp_path / "table.csv"
    assert edge_split.main(["measure", checkpoints["hier"], checkpoints["flat"], "--table", str(table)]) == 0
    assert signal.getsignal(signal.SIGPIPE) == signal.SIG_IGN  # main leaves the test process's SIGPIPE alone
    rows = edge_split.read_table(str(table))
    hier = [r for r in rows if r["agent"] == "hier"]
    assert [(r["replan_every"], r["plan_delay"]) for r in hier] == [("1", "0"), ("1", "3"), ("5", "0"), ("5", "3")]
    assert [r["agent"] for r in rows].count("flat") == 1
    for r in hier:  # FetchPush: T = 50 steps, goals of 3 and states of 25 float32 numbers
        messages = math.ceil(50 / int(r["replan_every"]))
        assert (int(r["messages_per_episode"]), int(r["bytes_down_per_episode"]), int(r["bytes_up_per_episode"])) \
            == (messages, messages * 3 * 4, messages * 25 * 4)
    assert hier[0]["collection_steps_per_second"] == hier[1]["collection_steps_per_second"]  # D: evaluation only
    with open(edge_split.mhrl.__file__, "rb") as f:  # the study's code: the mhrl.py that measured
        study_code = hashlib.sha256(f.read()).hexdigest()[:12]
    assert all(r["study_code"] == study_code for r in rows)
    assert {r["agent"]: r["trained_precision"] for r in rows} == {"hier": "fp32", "flat": "bf16"}  # measured in fp32
    for agent in ["hier", "flat"]:  # K = 1, D = 0 is the score `mhrl.py --eval` prints for the same episodes
        out = subprocess.run([sys.executable, os.path.join(ROOT, "mhrl.py"), "--eval", checkpoints[agent],
                              "--eval-episodes", "6", "--seed", "0", "--precision", "fp32", "--threads", "1"],
                             check=True, capture_output=True, text=True).stdout
        row = next(r for r in rows if r["agent"] == agent)
        assert f"success rate {float(row['success_rate']):.3f} over 6 episodes" in out
    # Measuring a checkpoint again replaces its rows.
    assert edge_split.main(["measure", checkpoints["flat"], "--table", str(table)]) == 0
    assert len(edge_split.read_table(str(table))) == len(rows)


def synthetic_rows(hier_scores, flat_scores, run_code="aaaaaaaaaaaa"):
    base = {"env": "FetchPush-v4", "study_code": "bbbbbbbbbbbb", "run_code": run_code,
            "bytes_down_per_episode": "600", "collection_steps_per_second": "1000"}
    rows = [{**base, "run": f"hier{i}", "agent": "hier", "replan_every": "1", "plan_delay": "0",
             "success_rate": str(x)} for i, x in enumerate(hier_scores)]
    return rows + [{**base, "run": f"flat{i}", "agent": "flat", "replan_every": "", "plan_delay": "",
                    "success_rate": str(x)} for i, x in enumerate(flat_scores)]


def test_the_report_gives_a_verdict_by_the_rule_with_three_checkpoints_a_side_and_waits_before(tmp_path):
    figure = str(tmp_path / "figure.png")
    lines = edge_split.report(synthetic_rows([0.6, 0.7, 0.8], [0.1, 0.2, 0.15]), figure)
    assert any(line.startswith("| 1 | 0 |") and line.endswith("| holds |") for line in lines)
    assert os.path.getsize(figure) > 0
    lines = edge_split.report(synthetic_rows([0.6, 0.7], [0.1, 0.2, 0.15]), figure)
    assert any("pending (2 and 3 checkpoints" in line for line in lines)
    lines = edge_split.report(synthetic_rows([0.1, 0.7, 0.3], [0.1, 0.2, 0.15]), figure)
    assert any(line.endswith("| inconclusive |") for line in lines)


def test_the_report_refuses_to_compare_checkpoints_trained_by_different_code(tmp_path):
    rows = synthetic_rows([0.6, 0.7, 0.8], [0.1, 0.2, 0.15])
    rows[-1]["run_code"] = "cccccccccccc"
    lines = edge_split.report(rows, str(tmp_path / "figure.png"))
    assert any("refused: runs of different code" in line and "cccccccccccc" in line for line in lines)
    assert not any(line.endswith("| holds |") for line in lines)


def test_the_reports_collection_speed_counts_only_checkpoints_measured_on_an_idle_machine(tmp_path):
    rows = synthetic_rows([0.6, 0.7, 0.8], [0.1, 0.2, 0.15])
    for row, (speed, load) in zip(rows, [("1000", "2.1"), ("300", "4.5"), ("1200", "2.3")]):
        row.update(collection_steps_per_second=speed, load_average=load)
    row_k1 = next(line for line in edge_split.report(rows, str(tmp_path / "f.png")) if line.startswith("| 1 | 0 |"))
    assert row_k1.split(" | ")[3] == "1100"  # the median of the two idle ones; 300 was measured beside runs
    for row in rows:
        row["load_average"] = "4.5"
    row_k1 = next(line for line in edge_split.report(rows, str(tmp_path / "f.png")) if line.startswith("| 1 | 0 |"))
    assert row_k1.split(" | ")[3] == "—"

