"""Starting an mhrl.py run that ends with the process that started it: results/run.py's Ray tasks
and results/tune_laptop.py's trials, so that stopping a batch or a study (or losing a node, or a
killed Ray worker) leaves no orphaned training run. mhrl's checkpoints are written atomically.

The run gets SIGTERM when its parent dies, however it dies: PR_SET_PDEATHSIG (Linux), made by
mhrl.parent_death_signal, the one place that knows the system call. It is set in the child before
exec, but not by a preexec_fn: that runs Python between fork and exec, which the subprocess docs
call unsafe in a process with threads, and a Ray worker has many (gRPC, its core worker). Instead
the child execs a short launcher, a fresh single-threaded Python, which makes the call and execs
the run. The launcher takes parent_death_signal from the very mhrl.py file (the runner's snapshot)
it then runs, not from the work tree, whose mhrl.py may be mid-edit while a batch runs. Loading it
imports torch: about 1.3 s of CPU per run started (two cores, measured), against runs of minutes
to hours whose wall_seconds start counting in mhrl.py itself.

The signal follows the *thread* that forked: a child of another thread would be killed when that
thread ends. So it is only used from the main thread (where Ray runs tasks and Tune's Trainable
methods).
"""
from __future__ import annotations

import os
import sys
import threading

LAUNCHER = ("import importlib.util, os, signal, sys\n"
            "parent, script = int(sys.argv[1]), sys.argv[2]\n"
            "spec = importlib.util.spec_from_file_location('mhrl_launched', script)  # the mhrl.py about to run\n"
            "mhrl = sys.modules[spec.name] = importlib.util.module_from_spec(spec)  # dataclasses look it up\n"
            "spec.loader.exec_module(mhrl)\n"
            "mhrl.parent_death_signal(signal.SIGTERM)()\n"
            "if os.getppid() != parent:\n"
            "    sys.exit(143)  # the parent died before the line above: no signal would come\n"
            "os.execv(sys.executable, [sys.executable, *sys.argv[2:]])\n")


def can_die_with_parent() -> bool:
    """Whether a run started from here can be tied to this process: on Linux, from the main thread."""
    return sys.platform.startswith("linux") and threading.current_thread() is threading.main_thread()


def dying_with_parent(command: list[str]) -> list[str]:
    """`command`, [python, an mhrl.py, *flags], to be started through the launcher: the same run,
    the same process (the launcher execs it), which gets SIGTERM when this process dies."""
    python, script, *flags = command
    return [python, "-c", LAUNCHER, str(os.getpid()), script, *flags]
