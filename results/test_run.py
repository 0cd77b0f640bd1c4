"""results/run.py end to end on a local Ray instance, with tiny runs (well under a minute on two cores).

Few end-to-end tests, because each runner start brings up Ray (several seconds). One runs a first
batch of three jobs (one of them results/baselines/hiro.py), then a second batch that resumes two
of them for one more epoch, skips the third (finished), and meets a job with a bad flag, which must
be reported with its last line of output and tried exactly twice. One starts a long run, gives it to
a second runner, which must refuse it, then stops the first with SIGINT. And, without Ray, the rules
for a job on a wall-clock budget (--minutes), the status list and the ETA.
"""
from __future__ import annotations

import csv
import hashlib
import os
import signal
import subprocess
import sys
import time

import pytest

RUNNER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "run.py")
sys.path.insert(0, os.path.dirname(RUNNER))
pytest.importorskip("ray")  # results/requirements.txt
pytestmark = pytest.mark.xdist_group("ray")  # one Ray instance at a time (pytest.ini)
import jobs  # noqa: E402  (results/ is not a package)
import run  # noqa: E402
TINY = ("--env PointMaze_Medium_Diverse_GR-v3 --cycles 1 --episodes 2 --updates 1 --batch-size 8 "
        "--eval-episodes 2 --hidden 16 --vector sync --seed 0")
HIRO = ("results/baselines/hiro.py --env FetchReach-v4 --worker small --cycles 1 --episodes 2 --eval-episodes 2 "
        "--batch-size 16")


def sha256_of(path: str) -> str:
    with open(path, "rb") as file:
        return hashlib.sha256(file.read()).hexdigest()[:12]


def runner_arguments(jobs_file: str, runs_dir: str, *flags: str) -> dict:
    """The arguments of a runner on a local Ray instance of its own, whatever RAY_ADDRESS says."""
    return {"args": [sys.executable, RUNNER, jobs_file, "--runs-dir", runs_dir, "--address", "local", *flags],
            "env": {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}, "text": True}


def run_batch(jobs_file: str, runs_dir: str, *flags: str) -> subprocess.CompletedProcess:
    # timeout: on a busy machine a batch of tiny runs takes minutes
    return subprocess.run(**runner_arguments(jobs_file, runs_dir, *flags), capture_output=True, timeout=900)


def start_runner(jobs_file: str, runs_dir: str) -> subprocess.Popen:
    """A runner in the background, with SIGINT ignored as `nohup run.py ... &` from a script starts it."""
    return subprocess.Popen(**runner_arguments(jobs_file, runs_dir), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))


def wait_for(path: str, seconds: float = 300) -> None:
    """Wait until path exists; fail here, naming it, if it has not appeared within `seconds`."""
    deadline = time.monotonic() + seconds
    while not os.path.exists(path):
        assert time.monotonic() < deadline, f"{path} did not appear within {seconds:.0f} s"
        time.sleep(0.5)


def epochs_in(log: str) -> list[int]:
    with open(log) as file:
        return [int(row["epoch"]) for row in csv.DictReader(file)]


def still_running(marker: str) -> list[str]:
    """Command lines of live processes that mention marker (our temporary folder)."""
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as file:
                command = file.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if marker in command and pid != str(os.getpid()):
            found.append(command)
    return found


def nothing_left_running(marker: str, seconds: float = 30) -> bool:
    """No process that mentions marker is left after a runner stopped (its runs die with it, soon)."""
    deadline = time.monotonic() + seconds
    while still_running(marker) and time.monotonic() < deadline:
        time.sleep(0.5)
    return still_running(marker) == []


def test_runner_runs_resumes_skips_finished_jobs_and_retries_a_failed_one_once(tmp_path):
    runs = str(tmp_path / "runs")
    experiment = tmp_path / "exp"  # a job's name: the jobs file's folder, then its log's path
    experiment.mkdir()
    first = experiment / "first.txt"
    first.write_text(f"# three tiny runs, one of another script\nhier/seed0.csv {TINY} --epochs 1\n"
                     f"flat/seed0.csv {TINY} --agent flat --epochs 1\nhiro/seed0.csv {HIRO} --epochs 1\n")
    done = run_batch(str(first), runs)
    assert done.returncode == 0, done.stdout + done.stderr
    assert epochs_in(experiment / "hier/seed0.csv") == [1]  # beside the jobs file, one row per epoch
    assert epochs_in(experiment / "flat/seed0.csv") == [1]
    assert epochs_in(experiment / "hiro/seed0.csv") == [1]
    assert all(os.path.exists(os.path.join(runs, f"exp-{agent}-seed0.pt")) for agent in ("hier", "flat", "hiro"))
    # The script ran from the batch's copy of the code, and its rows name this repository's files.
    with open(experiment / "hiro/seed0.csv") as file:
        row = next(csv.DictReader(file))
    assert row["code_sha256"] == sha256_of(os.path.join(run.ROOT, "results/baselines/hiro.py"))
    assert row["mhrl_sha256"] == sha256_of(os.path.join(run.ROOT, "mhrl.py"))
    assert "/code-" in open(os.path.join(runs, "exp-hiro-seed0.out")).readline()

    flat_files = [experiment / "flat/seed0.csv", *(os.path.join(runs, f"exp-flat-seed0{ext}") for ext in (".pt", ".out"))]
    untouched = [os.stat(path).st_mtime_ns for path in flat_files]
    second = experiment / "second.txt"
    second.write_text(f"hier/seed0.csv {TINY} --epochs 2\nflat/seed0.csv {TINY} --agent flat --epochs 1\n"
                      f"hiro/seed0.csv {HIRO} --epochs 2\nbad/seed0.csv {TINY} --epochs 1 --no-such-flag\n")
    done = run_batch(str(second), runs, "--at-once", "1")
    out = done.stdout
    assert done.returncode == 1, out + done.stderr  # a job failed for good
    assert "4 jobs, 1 already finished" in out and "so 1 run at a time" in out
    # One at a time, in the file's order: the bad job, which fails within seconds, could start only
    # once the resumed job had trained its epoch (with two at a time it fails first).
    lines = out.splitlines()
    assert lines.index("done: hier/seed0.csv (2 epochs in its log)") < min(
        i for i, line in enumerate(lines) if line.startswith("FAILED: bad/seed0.csv")), out
    # The finished job was not run again; the other one continued from its checkpoint.
    assert [os.stat(path).st_mtime_ns for path in flat_files] == untouched
    assert epochs_in(experiment / "hier/seed0.csv") == [1, 2] and epochs_in(experiment / "hiro/seed0.csv") == [1, 2]
    assert all(" --resume " in open(os.path.join(runs, f"exp-{name}-seed0.out")).readline() for name in ("hier", "hiro"))
    # The bad job: reported with its last line of output, tried once more, then given up.
    reports = [line for line in out.splitlines() if line.startswith("FAILED: bad/seed0.csv")]
    assert len(reports) == 2, out
    assert "try 1 of 2; trying again" in reports[0] and "try 2 of 2)" in reports[1]
    assert out.count("mhrl.py: error: unrecognized arguments: --no-such-flag") == 2, out
    assert not os.path.exists(experiment / "bad/seed0.csv")
    assert "0 queued, 1 failed" in out.splitlines()[-1]
    # Nothing of ours is left running: no training run, no Ray worker started from this folder.
    assert still_running(str(tmp_path)) == []


def test_a_jobs_name_is_its_folder_and_log_path_and_the_runs_folder_is_named_after_the_folder(tmp_path):
    """Checkpoints keep one name however the jobs file is laid out: results/fig3/jobs.txt's
    fetchpush/flat/seed0.csv is fig3-fetchpush-flat-seed0, in ~/mhrl-runs/fig3/ unless --runs-dir says."""
    (tmp_path / "fig3").mkdir()
    (tmp_path / "fig3" / "jobs.txt").write_text(f"fetchpush/flat/seed0.csv {TINY} --epochs 1\n")
    [job] = jobs.read_jobs(str(tmp_path / "fig3" / "jobs.txt"))
    assert job.name == "fig3-fetchpush-flat-seed0"
    assert run.default_runs_dir(str(tmp_path / "fig3" / "jobs.txt")) == os.path.expanduser("~/mhrl-runs/fig3")


def test_a_job_with_minutes_is_finished_by_its_clock_and_a_resume_gets_what_the_budget_has_left(tmp_path):
    job = jobs.Job("x/seed0.csv", ["--env", "FetchPush-v4", "--minutes", "30", "--epochs", "1000"])
    log = "epoch,wall_seconds\n1,600\n2,1200\n"  # 20 minutes trained
    assert not jobs.finished(job, log) and jobs.finished(job, log + "3,1805\n")
    (tmp_path / "run.csv").write_text(log)
    (tmp_path / "run.pt").write_bytes(b"")
    command = run.mhrl_command("python", "mhrl.py", job, str(tmp_path / "run.csv"), str(tmp_path / "run.pt"))
    assert command[command.index("--minutes") + 1] == "10" and "--resume" in command
    fresh = run.mhrl_command("python", "mhrl.py", job, str(tmp_path / "new.csv"), str(tmp_path / "new.pt"))
    assert fresh[fresh.index("--minutes") + 1] == "30" and "--resume" not in fresh
    line = run.Status([job], {job.name: log}).line()
    assert "1 jobs end by --minutes" in line and "ETA" not in line  # no epoch count to make one from


def test_the_eta_takes_each_jobs_pace_from_its_configuration_and_counts_untimed_ones_apart():
    fetch = [jobs.Job(f"push/seed{k}.csv", ["--env", "FetchPush-v4", "--seed", str(k), "--epochs", "10"])
             for k in range(3)]
    maze = jobs.Job("maze/seed0.csv", ["--env", "PointMaze_Medium_Diverse_GR-v3", "--epochs", "50"])
    texts = {fetch[0].name: "epoch,wall_seconds\n1,600\n2,1200\n",  # 10 min an epoch, 8 epochs left
             fetch[1].name: None, fetch[2].name: None, maze.name: None}
    status = run.Status([*fetch, maze], texts, slots=2)
    assert status.pace(fetch[1]) == status.pace(fetch[0]) == 600  # the seed is not the configuration
    assert status.pace(maze) is None
    # (8 + 10 + 10) epochs of 10 min, two at a time: 140 min; the maze's pace is not guessed
    assert "ETA 2 h 20 min for 3 jobs; 1 more, of configurations not yet timed" in status.line()
    status.update(maze, "epoch,wall_seconds\n1,120\n")
    assert status.line().endswith("ETA 3 h 09 min")  # and 49 epochs of 2 min
    status.update(maze, "epoch,epoch_seconds\n1,100\n2,140\n")  # a hiro.py log: no wall_seconds
    assert status.pace(maze) == 120 and status.line().endswith("ETA 3 h 08 min")  # and 48 of 2 min


def test_a_second_runner_refuses_a_running_job_and_sigint_stops_a_runner_started_with_sigint_ignored(tmp_path):
    """One long run for both: a second runner given the job refuses it and leaves its files alone;
    then SIGINT stops the first runner, started as `nohup run.py ... &` from a script starts it."""
    runs = str(tmp_path / "runs")
    jobs_file = tmp_path / "jobs.txt"
    jobs_file.write_text(f"slow/seed0.csv {TINY} --epochs 1000\n")
    first = start_runner(str(jobs_file), runs)
    try:
        wait_for(tmp_path / "slow" / "seed0.csv")  # running, and it has logged an epoch
        second = run_batch(str(jobs_file), runs, "--retries", "0", "--only", "slow/*")
        assert second.returncode == 1, second.stdout + second.stderr
        assert "so 1 run at a time" in second.stdout  # one job to run, so one slot however many CPUs
        name = f"{tmp_path.name}-slow-seed0"  # the jobs file's folder, then the log's path
        assert f"{name}.pt' is in use by another mhrl run (pid" in second.stdout, second.stdout
        assert os.path.exists(os.path.join(runs, f"{name}.csv"))  # not removed as a stale log
        assert first.poll() is None  # and the first runner's run goes on
        first.send_signal(signal.SIGINT)
        out, _ = first.communicate(timeout=120)  # Ray's wait returns to Python at least once a minute
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 130 and "interrupted: the running jobs stop" in out, out
    assert nothing_left_running(str(tmp_path))


def test_status_lists_finished_resumable_and_not_started_jobs_and_runs_nothing(tmp_path, capsys):
    runs = tmp_path / "runs"
    runs.mkdir()
    (tmp_path / "jobs.txt").write_text(f"a/seed0.csv {TINY} --epochs 2\nb/seed0.csv {TINY} --epochs 3\n"
                                       f"c/seed0.csv {TINY} --epochs 1\n")
    (tmp_path / "a").mkdir()
    (tmp_path / "a/seed0.csv").write_text("epoch\n1\n2\n")  # finished: both epochs are beside the jobs file
    b = f"{tmp_path.name}-b-seed0"  # the job's name: the jobs file's folder, then its log's path
    (runs / f"{b}.pt").write_bytes(b"")  # stopped after its first epoch, with its checkpoint
    (runs / f"{b}.csv").write_text("epoch\n1\n")
    assert run.main([str(tmp_path / "jobs.txt"), "--runs-dir", str(runs), "--status"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "finished     a/seed0.csv (2 epochs)"
    assert out[1].startswith("resumable    b/seed0.csv (epoch 1 of 3 epochs;")
    assert out[2] == "not started  c/seed0.csv (1 epoch)"
    assert out[3] == "1 finished, 1 resumable, 1 not started"
    # --only keeps the jobs whose log path matches one of its globs; one that matches none is an error.
    assert run.main([str(tmp_path / "jobs.txt"), "--runs-dir", str(runs), "--status", "--only", "[bc]/*"]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == "0 finished, 1 resumable, 1 not started"
    with pytest.raises(SystemExit):
        run.main([str(tmp_path / "jobs.txt"), "--runs-dir", str(runs), "--status", "--only", "d/*"])
    assert "--only d/*: no job of" in capsys.readouterr().err
    assert sorted(os.listdir(runs)) == [f"{b}.csv", f"{b}.pt"]  # nothing was run, no snapshot written

