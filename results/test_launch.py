"""results/launch.py: a run started through the launcher is the run itself, and ends with its parent."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
import threading
import time

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import launch  # noqa: E402

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG and /proc")


def a_run(tmp_path) -> str:
    """A stand-in for an mhrl.py snapshot: it says that it runs, and notes a SIGTERM in a file."""
    script = tmp_path / "mhrl_snapshot.py"
    script.write_text(textwrap.dedent(f"""\
        import signal, sys, time


        def terminated(signum, frame):
            open({str(tmp_path / "terminated")!r}, "w").close()
            sys.exit(143)


        if __name__ == "__main__":
            signal.signal(signal.SIGTERM, terminated)
            print("running", *sys.argv[1:], flush=True)
            time.sleep(600)
        """))
    return str(script)


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has ended
    except FileNotFoundError:
        return False


def test_a_launched_run_is_the_run_itself_and_gets_sigterm_when_its_parent_is_killed(tmp_path):
    script = a_run(tmp_path)
    parent_code = (f"import subprocess, sys, time; sys.path.insert(0, {HERE!r}); import launch\n"
                   f"child = subprocess.Popen(launch.dying_with_parent([sys.executable, {script!r}, '--flag', 'x']))\n"
                   "print(child.pid, flush=True)\n"
                   "time.sleep(600)\n")
    parent = subprocess.Popen([sys.executable, "-c", parent_code], stdout=subprocess.PIPE, text=True)
    child = None
    try:
        child = int(parent.stdout.readline())
        assert parent.stdout.readline().split() == ["running", "--flag", "x"]  # the launcher exec'd the run
        with open(f"/proc/{child}/cmdline", "rb") as f:
            assert f.read().split(b"\0")[1:-1] == [script.encode(), b"--flag", b"x"]  # same pid, no launcher left
        parent.kill()  # SIGKILL: the parent gets no chance to end its child itself
        parent.wait()
        deadline = time.monotonic() + 30
        while alive(child) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not alive(child)
        assert (tmp_path / "terminated").exists()  # ended by SIGTERM, the parent-death signal
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        if child is not None and alive(child):
            os.kill(child, 9)
        parent.stdout.close()


def test_the_launcher_runs_an_mhrl_snapshot_but_not_when_its_parent_died_before_the_signal_was_set(tmp_path):
    """The parent may die between the fork and the prctl; the orphan, reparented, would never get
    the signal. The launcher sees that its parent is not the one that started it, and exits."""
    snapshot = tmp_path / "mhrl_snapshot.py"
    shutil.copyfile(os.path.join(os.path.dirname(HERE), "mhrl.py"), snapshot)
    command = launch.dying_with_parent([sys.executable, str(snapshot), "--help"])
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "usage:" in done.stdout, done.stdout + done.stderr  # mhrl.py's own --help
    command[command.index(str(os.getpid()))] = "1"  # as if this process had died: the child's parent is another
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 143 and "usage:" not in done.stdout, done.stdout + done.stderr


def test_only_the_main_thread_ties_a_run_to_its_process():
    """The signal comes when the *thread* that forked ends: a run started from another would die with it."""
    assert launch.can_die_with_parent()
    other: list[bool] = []
    thread = threading.Thread(target=lambda: other.append(launch.can_die_with_parent()))
    thread.start()
    thread.join()
    assert other == [False]
