"""The runs behind results/, on Ray: one `python mhrl.py ... --threads 1` per CPU.

    pip install -r results/requirements.txt
    python results/run.py results/fig3/jobs.txt                       # a local Ray instance, one run per CPU
    python results/run.py results/fig3/jobs.txt --address HOST:6379   # an existing Ray cluster (or RAY_ADDRESS=...)
    python results/run.py results/fig3/jobs.txt --commit              # also git-commit each log as it finishes
    python results/run.py results/fig3/jobs.txt --status              # what is finished, what resumes, what remains
    python results/run.py results/fig3/jobs.txt --only 'egg*' --at-once 1   # some of the jobs, one at a time

Each line of a jobs file is "<log> <mhrl.py flags>", the log's path relative to the jobs file's
folder (results/jobs.py); `#` starts a comment. A line may name another script that keeps mhrl.py's
rules, e.g. "<log> results/baselines/hiro.py <its flags>". Each job is a Ray task that needs one CPU and runs
mhrl.py in a subprocess with `--threads 1`, its checkpoint, its log as it is being written and its
output (`NAME.out`) in the runs folder, by default ~/mhrl-runs/<the jobs file's folder name>/
(outside the work tree: a checkpoint holds the replay buffer). As each epoch ends the task sends the
log back and the runner writes it to its place beside the jobs file, so a cluster needs no shared
folder for the logs; to resume a job on another node than the one that saved its checkpoint, give
--runs-dir a folder that every node mounts.

A job whose log already has its --epochs rows (or, for a job with --minutes M, M minutes of
training in its wall_seconds column; each resume gets what is left) is finished and is not run
again; a job whose checkpoint exists resumes from it (the same numbers as an uninterrupted run), so
the runner can be started again after an interruption, or with more --epochs in the jobs file. A
job that fails is reported with the last lines of its output and tried once more (again resuming
if it saved a checkpoint). Every job runs the copy of mhrl.py (and of its script) taken when the
runner started, so the code can be edited while a batch runs.

Jobs start in the jobs file's order, as many at a time as the cluster has CPUs, or fewer with
--at-once (a run whose envs step in processes of their own, --vector async, keeps more than its
one CPU busy). --only GLOB keeps the jobs whose log path matches (fnmatch; repeatable). A job that
another runner is running now fails at once rather than run twice: mhrl.py locks its checkpoint
and its log. (A run logs an epoch only after saving its checkpoint, so a log with no checkpoint
beside it, which a task removes, is never a live run's.)
"""
from __future__ import annotations

import argparse
import csv
import fcntl
import fnmatch
import hashlib
import io
import os
import shlex
import signal
import socket
import subprocess
import sys
import time

import ray

import launch  # results/launch.py
from jobs import Job, finished, log_rows, read_jobs, read_text, trained_minutes  # results/jobs.py

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TAIL_LINES = 10         # of a failed job's output, in the report
POLL_SECONDS = 1.0      # how often a task looks at its run's log
TTY_STATUS_SECONDS = 2  # status line refresh on a terminal; in a file or a pipe, once a minute
FILE_STATUS_SECONDS = 60


def mhrl_command(python: str, snapshot: str, job: Job, log: str, checkpoint: str) -> list[str]:
    """The one place that knows mhrl.py's rules for starting and resuming a run."""
    if os.path.exists(checkpoint):
        # A resumed run keeps its settings; only --epochs, --log, --save and --threads may be given,
        # and --minutes, which counts this invocation only: a resume gets what the budget has left.
        epochs = ["--epochs", str(job.epochs)] if job.epochs else []
        left = ([] if job.minutes is None else
                ["--minutes", f"{max(job.minutes - trained_minutes(read_text(log)), 0.001):g}"])
        return [python, snapshot, "--resume", checkpoint, "--log", log, "--threads", "1", *epochs, *left]
    # A fresh start: its log and checkpoint paths must be free (the task removes a stale log first).
    return [python, snapshot, *job.arguments, "--log", log, "--save", checkpoint, "--threads", "1"]


def default_runs_dir(jobs_file: str) -> str:
    """~/mhrl-runs/<the jobs file's folder name>: results/fig3/jobs.txt's checkpoints go to ~/mhrl-runs/fig3/."""
    folder = os.path.basename(os.path.dirname(os.path.abspath(jobs_file)))
    return os.path.join(os.path.expanduser("~"), "mhrl-runs", folder)


def write_atomically(path: str, text: str) -> None:
    """By rename: never half written. The temporary file is this process's own, as several tasks on
    one node may write the same snapshot at once. (A log's text is copied as the run wrote it, with
    mhrl.write_csv: nothing here formats a CSV.)"""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    temporary = f"{path}.{os.getpid()}.tmp"
    with open(temporary, "w") as file:
        file.write(text)
    os.replace(temporary, path)


# --- The task: one run of mhrl.py on one CPU of the cluster ------------------------------------------
def write_snapshot(sources: dict[str, str], job: Job, runs_dir: str) -> str:
    """The copy of the code a job runs, written once per node and version: mhrl-<sha>.py for mhrl.py;
    for another script, a folder code-<sha>/ with it and mhrl.py in the repository's layout, so that
    it imports the mhrl.py of the same batch. Returns the path of the copy to run."""
    def sha(*texts: str) -> str:
        return hashlib.sha256("\0".join(texts).encode()).hexdigest()[:12]

    if job.script == "mhrl.py":
        snapshot = os.path.join(runs_dir, f"mhrl-{sha(sources['mhrl.py'])}.py")
        files = {snapshot: sources["mhrl.py"]}
    else:
        folder = os.path.join(runs_dir, f"code-{sha(sources['mhrl.py'], job.script, sources[job.script])}")
        snapshot = os.path.join(folder, job.script)
        files = {os.path.join(folder, "mhrl.py"): sources["mhrl.py"], snapshot: sources[job.script]}
    for path, text in files.items():
        if not os.path.exists(path):
            write_atomically(path, text)
    return snapshot


@ray.remote(num_cpus=1, num_returns="streaming", max_retries=0)
def run_job(sources: dict[str, str], job: Job, runs_dir: str):
    """Run one job; yield ("started", host), then ("log", text) after each epoch, then
    ("exit", returncode, last lines of output, log text)."""
    os.makedirs(runs_dir, exist_ok=True)
    snapshot = write_snapshot(sources, job, runs_dir)
    log, checkpoint, out = (os.path.join(runs_dir, job.name + ext) for ext in (".csv", ".pt", ".out"))
    if not os.path.exists(checkpoint) and os.path.exists(log):
        os.remove(log)  # rows of a run that saved no checkpoint cannot be resumed
    command = mhrl_command(sys.executable, snapshot, job, log, checkpoint)
    yield ("started", socket.gethostname())
    with open(out, "w") as output:
        output.write(f"$ {shlex.join(command)}\n")
        output.flush()
        # The run gets SIGTERM when this Ray worker dies, so that stopping the runner (or losing a node)
        # leaves no orphaned training run (results/launch.py).
        started = launch.dying_with_parent(command) if launch.can_die_with_parent() else command
        process = subprocess.Popen(started, cwd=runs_dir, stdout=output, stderr=subprocess.STDOUT,
                                   stdin=subprocess.DEVNULL)
        try:
            sent = None
            while True:
                try:
                    process.wait(timeout=POLL_SECONDS)
                    break
                except subprocess.TimeoutExpired:
                    pass
                text = read_text(log)
                if log_rows(text) != log_rows(sent):
                    sent = text
                    yield ("log", text)
        finally:
            if process.poll() is None:  # the task was cancelled
                process.terminate()
                process.wait()
    with open(out) as output:
        tail = output.read().splitlines()[-TAIL_LINES:]
    yield ("exit", process.returncode, tail, read_text(log))


# --- The driver ----------------------------------------------------------------------------------
def job_status(job: Job, log_text: str | None, runs_dir: str) -> str:
    """One line of --status: finished (its log beside the jobs file has every epoch), resumable (its
    checkpoint is in the runs folder, at the epoch of the log there; a job running now shows so once
    its first epoch has saved), or not started."""
    def epochs(n) -> str:
        return f"{n} epoch{'s' * (n != 1)}"

    wanted = f"{job.minutes:g} min" if job.minutes is not None else epochs(job.epochs)
    if finished(job, log_text):
        return f"finished     {job.log} ({epochs(log_rows(log_text))})"
    if os.path.exists(os.path.join(runs_dir, job.name + ".pt")):
        reached = log_rows(read_text(os.path.join(runs_dir, job.name + ".csv")))
        return f"resumable    {job.log} (epoch {reached} of {wanted}; its checkpoint is in {runs_dir})"
    return f"not started  {job.log} ({wanted})"


def commit(path: str, message: str) -> str:
    """git add + commit of one file, under a lock shared by every runner of this repository (git
    refuses two commits at once). Returns git's complaint, or '' on success."""
    folder = os.path.dirname(path)
    git_dir = subprocess.run(["git", "-C", folder, "rev-parse", "--git-common-dir"],
                             capture_output=True, text=True).stdout.strip()
    if not git_dir:
        return f"{folder} is not in a git repository"
    with open(os.path.join(folder, git_dir, "mhrl-commit-lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        for git in (["add", "--", path], ["commit", "-q", "-m", message, "--", path]):
            done = subprocess.run(["git", "-C", folder, *git], capture_output=True, text=True)
            if done.returncode:
                return (done.stdout + done.stderr).strip()
    return ""


def configuration(job: Job) -> tuple[str, ...]:
    """A job's flags but for its seed and epoch count: the runs that take as long per epoch."""
    dropped = {i for i, flag in enumerate(job.flags) if flag in ("--seed", "--epochs")}
    return tuple(flag for i, flag in enumerate(job.flags) if i not in dropped and i - 1 not in dropped)


def duration(seconds: float) -> str:
    minutes = round(seconds / 60)
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{max(minutes, 1)} min"


class Status:
    """Counts and an ETA on one line: rewritten in place on a terminal, printed at most once a minute
    otherwise. The ETA adds up, over the jobs still to run, the epochs each has left times its pace
    (the wall seconds per epoch of its own log, else of the logs of its configuration: the same
    flags but for --seed), shared among the runs going at once; jobs of a configuration with no
    epoch timed yet are counted beside it, not guessed (an epoch of another env or agent can take a
    tenfold different time)."""

    def __init__(self, jobs: list[Job], texts: dict[str, str | None], slots: int = 1):
        self.jobs, self.slots = jobs, slots
        self.rows, self.seconds = {}, {}
        for job in jobs:
            self.update(job, texts[job.name])
        self.state = {job.name: "queued" for job in jobs}
        self.tty = sys.stdout.isatty()
        self.shown_at = -float("inf")

    def update(self, job: Job, text: str | None) -> None:
        """A job's log as it now is: its epochs and its training wall clock (mhrl.py logs it as
        wall_seconds; hiro.py logs only each epoch's epoch_seconds)."""
        rows = list(csv.DictReader(io.StringIO(text))) if text else []
        self.rows[job.name] = len(rows)
        self.seconds[job.name] = (float(rows[-1]["wall_seconds"] or 0) if rows and "wall_seconds" in rows[-1]
                                  else sum(float(row.get("epoch_seconds") or 0) for row in rows))

    def pace(self, job: Job) -> float | None:
        """Wall seconds per epoch: its own log's, else the mean of its configuration's logs."""
        def mean_pace(names: list[str]) -> float | None:
            known = [self.seconds[n] / self.rows[n] for n in names if self.rows[n] and self.seconds[n]]
            return sum(known) / len(known) if known else None
        return mean_pace([job.name]) or mean_pace([j.name for j in self.jobs if configuration(j) == configuration(job)])

    def line(self) -> str:
        count = {s: sum(v == s for v in self.state.values()) for s in ("done", "running", "queued", "failed")}
        by_epochs = [job for job in self.jobs if job.minutes is None]  # the others end by their clock
        total = sum(job.epochs or 0 for job in by_epochs)
        done_epochs = sum(min(self.rows[job.name], job.epochs or 0) for job in by_epochs)
        to_run = [job for job in by_epochs if self.state[job.name] in ("running", "queued")
                  and (job.epochs or 0) > self.rows[job.name]]
        timed = [(job, self.pace(job)) for job in to_run]
        untimed = sum(pace is None for _, pace in timed)
        left = sum(((job.epochs or 0) - self.rows[job.name]) * pace for job, pace in timed if pace is not None)
        if not to_run:
            eta = "0 min"
        elif untimed == len(to_run):
            eta = "after the first epoch"
        else:
            eta = duration(left / max(1, min(self.slots, len(to_run) - untimed)))
            if untimed:
                eta += f" for {len(to_run) - untimed} jobs; {untimed} more, of configurations not yet timed"
        clocked = len(self.jobs) - len(by_epochs)
        return (f"{time.strftime('%H:%M')} | {count['done']}/{len(self.jobs)} done, {count['running']} running, "
                f"{count['queued']} queued, {count['failed']} failed"
                + (f" | epochs {done_epochs}/{total} | ETA {eta}" if by_epochs else "")
                + (f" | {clocked} jobs end by --minutes" + (", not counted in the ETA" if by_epochs else "") if clocked else ""))

    def show(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self.shown_at >= (TTY_STATUS_SECONDS if self.tty else FILE_STATUS_SECONDS):
            print(f"\r\033[K{self.line()}" if self.tty else self.line(), end="" if self.tty else "\n", flush=True)
            self.shown_at = now

    def say(self, text: str) -> None:
        """An event (a job finished or failed), on its own lines."""
        print(("\r\033[K" if self.tty else "") + text, flush=True)
        if self.tty:
            self.show(force=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("jobs", help="jobs file: one '<log> <mhrl.py flags>' a line")
    parser.add_argument("--address", default=None,
                        help="Ray cluster to run on (host:port, ray://host:port, 'local' for a new local instance); "
                             "default: $RAY_ADDRESS, else a local instance")
    parser.add_argument("--runs-dir", default=None,
                        help="checkpoints, outputs and the mhrl.py snapshot [~/mhrl-runs/<the jobs file's folder name>]")
    parser.add_argument("--commit", action="store_true", help="git-commit each log as soon as its job succeeds")
    parser.add_argument("--retries", type=int, default=1, help="further tries of a failed job [1]")
    parser.add_argument("--dashboard", action="store_true",
                        help="start a local instance with Ray's dashboard (off: it costs a few seconds and some CPU)")
    parser.add_argument("--status", action="store_true",
                        help="list each job as finished, resumable or not started, and stop (no Ray, nothing run)")
    parser.add_argument("--only", action="append", metavar="GLOB",
                        help="only the jobs whose log path matches GLOB (fnmatch, e.g. 'slide/*'; repeatable)")
    parser.add_argument("--at-once", type=int, default=None, metavar="N",
                        help="at most N runs at a time [one per CPU of the cluster]")
    args = parser.parse_args(argv)
    if args.at_once is not None and args.at_once < 1:
        parser.error("--at-once must be at least 1")

    jobs = read_jobs(args.jobs)
    if args.only:
        jobs = [job for job in jobs if any(fnmatch.fnmatchcase(job.log, glob) for glob in args.only)]
        if not jobs:
            parser.error(f"--only {' '.join(args.only)}: no job of {args.jobs} matches")
    logs_dir = os.path.dirname(os.path.abspath(args.jobs))
    runs_dir = os.path.abspath(os.path.expanduser(args.runs_dir or default_runs_dir(args.jobs)))
    sources = {}  # the snapshot: every job of this batch runs these texts
    for script in dict.fromkeys(["mhrl.py", *(job.script for job in jobs)]):
        try:
            with open(os.path.join(ROOT, script)) as file:
                sources[script] = file.read()
        except OSError:
            parser.error(f"{args.jobs} names '{script}', which is not a file of this repository")

    log_path = {job.name: os.path.join(logs_dir, job.log) for job in jobs}
    texts = {job.name: read_text(log_path[job.name]) for job in jobs}
    status = Status(jobs, texts)
    todo = [job for job in jobs if not finished(job, texts[job.name])]
    if args.status:
        lines = [job_status(job, texts[job.name], runs_dir) for job in jobs]
        print("\n".join(lines))
        print(", ".join(f"{sum(line.startswith(state) for line in lines)} {state}"
                        for state in ("finished", "resumable", "not started")))
        return 0
    for job in jobs:
        if job not in todo:
            status.state[job.name] = "done"
    print(f"{args.jobs}: {len(jobs)} jobs, {len(jobs) - len(todo)} already finished; runs in {runs_dir}", flush=True)
    if not todo:
        return 0

    # A new local instance unless told otherwise: ray.init() with no address would join whatever
    # instance /tmp/ray last recorded, even one that has died since (it then waits, and fails).
    address = args.address or os.environ.get("RAY_ADDRESS", "") or "local"
    # include_dashboard only matters when ray.init starts a local instance; Ray Client takes no such option.
    ray.init(address=address, **({} if address.startswith("ray://") else {"include_dashboard": args.dashboard}))
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # kill PID: stop as on Ctrl-C
    # A background job of a non-interactive shell (`nohup run.py ... &` in a script) starts with SIGINT
    # ignored, and Python keeps it so: take it back, so that `kill -INT` stops the batch there too.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    cpus = max(1, int(ray.cluster_resources().get("CPU", 0)))
    status.slots = min(cpus, args.at_once or cpus, len(todo))  # no more slots than jobs to run
    print(f"Ray: {cpus} CPUs, so {status.slots} run{'s' * (status.slots != 1)} at a time", flush=True)
    sources_ref = ray.put(sources)
    attempts = {job.name: 1 for job in todo}
    by_generator, host = {}, {}
    waiting = list(todo)  # not yet handed to Ray: at most status.slots tasks are out at once
    failures = 0
    try:
        while by_generator or waiting:
            while waiting and len(by_generator) < status.slots:
                job = waiting.pop(0)
                by_generator[run_job.remote(sources_ref, job, runs_dir)] = job
            status.show()
            ready, _ = ray.wait(list(by_generator), num_returns=1,
                                timeout=TTY_STATUS_SECONDS if status.tty else FILE_STATUS_SECONDS)
            for generator in ready:
                job = by_generator[generator]
                try:
                    event = ray.get(next(generator))
                except StopIteration:
                    event = ("exit", -1, ["(the task ended without a result)"], None)
                except Exception as error:  # the task or its worker died
                    event = ("exit", -1, str(error).splitlines()[-TAIL_LINES:], None)
                if event[0] == "started":
                    status.state[job.name], host[job.name] = "running", event[1]
                    continue
                text = event[1] if event[0] == "log" else event[3]
                if text:
                    write_atomically(log_path[job.name], text)
                    status.update(job, text)
                if event[0] == "log":
                    continue
                del by_generator[generator]
                code, tail = event[1], event[2]
                if code == 0:
                    status.state[job.name] = "done"
                    rows = status.rows[job.name]
                    status.say(f"done: {job.log} ({rows} epoch{'s' * (rows != 1)} in its log)")
                    if args.commit:
                        trouble = commit(log_path[job.name], f"results: {os.path.relpath(log_path[job.name], ROOT)} (exit 0)")
                        if trouble:
                            status.say(f"  not committed: {trouble}")
                    continue
                where = f"{host.get(job.name, '?')}:{os.path.join(runs_dir, job.name + '.out')}"
                retry = attempts[job.name] <= args.retries
                status.say(f"FAILED: {job.log} (exit {code}, try {attempts[job.name]} of {args.retries + 1}"
                           f"{'; trying again' if retry else ''}); last lines of {where}:\n"
                           + "\n".join(f"    {line}" for line in tail))
                if retry:
                    attempts[job.name] += 1
                    status.state[job.name] = "queued"
                    waiting.insert(0, job)  # its next try goes before the jobs not yet started
                else:
                    status.state[job.name] = "failed"
                    failures += 1
        status.show(force=True)
        if status.tty:
            print()
    except KeyboardInterrupt:
        status.say("interrupted: the running jobs stop; their checkpoints let the next start resume them")
        return 130
    finally:
        ray.shutdown()
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
