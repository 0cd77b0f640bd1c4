"""Starting an mhrl.py run that ends with the process that started it: results/run.py's Ray tasks
and results/studies/laptop_preset/tune_laptop.py's trials, so that stopping a batch or a study (or
losing a node, or a killed Ray worker) leaves no orphaned training run. mhrl's checkpoints are
written atomically.

The run gets SIGTERM when its parent dies, however it dies: prctl(PR_SET_PDEATHSIG) on Linux, a
no-op elsewhere. It is set in the child before exec, but not by a preexec_fn: that runs Python
between fork and exec, which the subprocess docs call unsafe in a process with threads, and a Ray
worker has many (gRPC, its core worker). Instead the child execs a short launcher, a fresh
single-threaded Python that imports nothing but the standard library, makes the call and execs the
run.

The signal follows the *thread* that forked: a child of another thread would be killed when that
thread ends. So it is only used from the main thread (where Ray runs tasks and Tune's Trainable
methods).
"""
from __future__ import annotations

import os
import sys
import threading

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
LAUNCHER = ("import ctypes, os, signal, sys\n"
            "parent = int(sys.argv[1])\n"
            f"ctypes.CDLL(None, use_errno=True).prctl({PR_SET_PDEATHSIG}, int(signal.SIGTERM))\n"
            "if os.getppid() != parent:\n"
            "    sys.exit(143)  # the parent died before the line above: no signal would come\n"
            "os.execv(sys.executable, [sys.executable, *sys.argv[2:]])\n")


def can_die_with_parent() -> bool:
    """Whether a run started from here can be tied to this process: on Linux, from the main thread."""
    return sys.platform.startswith("linux") and threading.current_thread() is threading.main_thread()


def dying_with_parent(command: list[str]) -> list[str]:
    """`command`, [python, an mhrl.py, *flags], to be started through the launcher: the same run,
    the same process (the launcher execs it), which gets SIGTERM when this process dies. Only for
    where can_die_with_parent() holds; elsewhere start `command` itself."""
    python, *run = command
    return [python, "-c", LAUNCHER, str(os.getpid()), *run]
