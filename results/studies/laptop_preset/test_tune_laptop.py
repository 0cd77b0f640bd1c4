"""Tests of tune_laptop.py: the study end to end on Ray at a tiny budget, and that ending a trial (as
ASHA does) ends its mhrl.py run and the run's env processes.

    pytest results/studies/laptop_preset/test_tune_laptop.py      # about a minute on two idle cores

The networks here are tiny (--extra='--hidden 16') only so that an epoch takes a second; a real
study fixes every setting but the schedule.
"""
import csv
import importlib.util
import json
import os
import shutil
import subprocess
import sys

import pytest

pytest.importorskip("ray")
pytest.importorskip("ray.tune")  # Tune needs pyarrow: pip install "ray[tune]"
pytestmark = pytest.mark.xdist_group("ray")  # one Ray instance at a time (pytest.ini)

HERE = os.path.dirname(os.path.abspath(__file__))
SCRIPT = os.path.join(HERE, "tune_laptop.py")
spec = importlib.util.spec_from_file_location("tune_laptop", SCRIPT)
tune_laptop = importlib.util.module_from_spec(spec)
spec.loader.exec_module(tune_laptop)

FETCH_HORIZON = 50
REFERENCE = {"label": "reference", "episodes": 2, "cycles": 2, "updates": 2, "batch_size": 64,
             "eval_episodes": 2, "vector": "sync", "threads": 1}
TINY = {"space": {"episodes": [1, 2], "cycles": [2], "updates": [1, 2], "batch_size": [64],
                  "eval_episodes": [2], "vector": ["sync"], "threads": [1]},
        "points": [REFERENCE]}


def group_members(group: int) -> list[int]:
    """PIDs of the live processes (zombies excluded) in a process group, from /proc."""
    members = []
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()  # after "pid (comm)": state ppid pgrp ...
            except OSError:
                continue
            if int(fields[2]) == group and fields[0] != "Z":
                members.append(int(name))
    return members


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_study_runs_end_to_end_and_leaves_no_process_behind(tmp_path):
    space = tmp_path / "space.json"
    space.write_text(json.dumps(TINY))
    out, runs = tmp_path / "study", tmp_path / "runs"
    minutes = 0.3
    done = subprocess.run([sys.executable, SCRIPT, "--env", "FetchPush-v4", "--agent", "hier", "--samples", "2",
                           "--minutes", str(minutes), "--space", str(space), "--extra=--hidden 16",
                           "--out", str(out), "--runs-dir", str(runs)],
                          capture_output=True, text=True, timeout=900)  # a busy machine: minutes
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]

    rows = read_csv(out / "trials.csv")
    recorded = json.loads((out / "search_space.json").read_text())
    assert [r["label"] for r in rows] == [t["label"] for t in recorded["trials"]]
    assert rows[0]["label"] == "reference" and len(rows) == 2
    other = recorded["trials"][1]
    assert all(other[k] in TINY["space"][k] for k in tune_laptop.SCHEDULE)  # drawn from the space,
    assert {k: other[k] for k in tune_laptop.SCHEDULE} != {k: REFERENCE[k] for k in tune_laptop.SCHEDULE}  # not a repeat
    assert recorded["asha"]["rungs"] == pytest.approx([0.05, 0.1, 0.2])  # minutes / 6, then doubling

    # The study folder keeps the study's record and each trial's log; the rest is in the runs folder.
    assert sorted(os.listdir(out)) == ["best.txt", "search_space.json", "trials", "trials.csv"]
    assert all(name.startswith("log.csv") for row in rows for name in os.listdir(out / "trials" / row["label"]))
    assert (runs / "ray_tune").is_dir() and (runs / "mhrl_snapshot.py").is_file()
    for row in rows:
        log = [r for r in read_csv(out / "trials" / row["label"] / "log.csv")
               if float(r["wall_seconds"]) <= 60 * minutes]
        status = json.loads((runs / f"{row['label']}.status.json").read_text())
        assert row["outcome"] == "ran to the budget" or row["outcome"].startswith("stopped by ASHA"), row["outcome"]
        assert int(row["epochs"]) == len(log) >= 1
        # The trial reports what its run logged: success at the last epoch within the budget, counters.
        assert row["final_success"] == log[-1]["success_rate"]
        assert float(row["minutes"]) == pytest.approx(float(log[-1]["wall_seconds"]) / 60, abs=1e-3)
        assert float(row["minutes"]) <= minutes
        assert int(row["env_steps"]) == len(log) * int(row["cycles"]) * int(row["episodes"]) * FETCH_HORIZON
        assert int(row["total_updates"]) == len(log) * int(row["cycles"]) * int(row["updates"])
        assert row["precision"] in ("fp32", "bf16")  # --precision auto, resolved by the run
        assert "--hidden 16" in row["flags"] and "--threads 1" in row["flags"] and "--seed 0" in row["flags"]
        if row["stopped_by_asha"] == "True":  # ASHA stopped it while it ran: the trial ended the run
            assert status["ended"] == "stopped by Tune" and float(row["stopped_at_minutes"]) < minutes
        else:  # the run stopped itself at its --minutes, exit code 0
            assert status["ended"] == "by itself" and status["returncode"] == 0
        # No orphans: nothing is left of the run's process group (mhrl.py and its env processes),
        # and the run was started to get SIGTERM should its Ray worker die (Trainable on the main thread).
        assert status["parent_death_signal"] is True
        assert group_members(status["pid"]) == []

    finished = [r for r in rows if r["outcome"] == "ran to the budget"]
    best = (out / "best.txt").read_text()
    winner = max(finished, key=lambda r: (float(r["final_success"]), float(r["best_success"])))
    assert f"winner: {winner['label']}\n" in best
    assert tune_laptop.shlex.join(tune_laptop.schedule_flags(winner)) in best
    assert "--eval-episodes 100" in best  # the measurement that decides, after the study
    assert "figure: " in done.stdout and os.path.getsize(str(out) + ".png") > 0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="process groups and /proc")
def test_ending_a_trial_ends_its_run_and_its_env_processes(tmp_path):
    snapshot = tmp_path / "mhrl_snapshot.py"
    shutil.copyfile(tune_laptop.MHRL, snapshot)
    study = {"env": "FetchPush-v4", "agent": "hier", "minutes": 5.0, "seed": 0, "extra": ["--hidden", "16"],
             "out": str(tmp_path), "runs_dir": str(tmp_path / "runs"), "snapshot": str(snapshot)}
    # --vector async: the envs step in processes of their own, which ending the trial must end too
    run = tune_laptop.TrialRun(study, dict(REFERENCE, cycles=1, vector="async"))
    try:
        first = run.step()  # blocks until the first epoch's row is in the log
        assert first["epoch"] == 1 and first["env_steps"] == 1 * 2 * FETCH_HORIZON and first["minutes"] > 0
        assert len(group_members(run.process.pid)) >= 3  # mhrl.py and its two env processes
    finally:
        run.end()  # what Tune's cleanup() does when ASHA stops a trial
    assert group_members(run.process.pid) == []
    status = json.loads((tmp_path / "runs" / "reference.status.json").read_text())
    assert status["ended"] == "stopped by Tune" and status["reported_rows"] == 1
