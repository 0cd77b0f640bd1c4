"""Whether two versions of mhrl.py compute the same numbers: the command behind a line of
results/equivalences.txt.

    python results/equivalence.py OLD NEW      # each a path to an mhrl.py, or a git revision of this repo
    python results/equivalence.py --precision bf16 OLD NEW   # the same runs with bf16 products

Both versions train the same six small fixed-seed runs (fp32, or bf16: the same machine runs both), one of each agent (flat and hierarchical;
small, capable and quadrant workers; MRN and concat critics; FetchPush and PointMaze; lambda 0, 0.5
and 1; 2 and 3 hops), two epochs each, in one process and one thread each, and every column of the
two logs is compared to the last digit, except the wall times and the provenance columns (which say
which code ran), and the settings columns that only one of the logs has. A version that has --flat-acting-every runs it at 1, every epoch, as versions before
it did. If every log is identical, the script prints the line to add to results/equivalences.txt and
exits 0; otherwise it names the first column that differs and exits 1. About a minute on two cores.
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NOT_COMPARED = {"collect_seconds", "update_seconds", "eval_seconds", "epoch_seconds", "wall_seconds",
                "code_sha256", "code_commit", "torch_version", "cpu_amx"}
# Settings columns that an older version's log lacks: compared where both logs have them.
SETTINGS_COLUMNS = {"flat_acting_every", "replan_every", "plan_delay", "env", "agent", "worker", "critic", "hops",
                    "lam", "seed", "cycles", "episodes", "updates_per_cycle", "batch_size", "eval_episodes"}
SCHEDULE = ["--cycles", "2", "--episodes", "2", "--updates", "4", "--batch-size", "64", "--eval-episodes", "4",
            "--epochs", "2", "--threads", "1", "--seed", "3", "--vector", "sync",
            "--hidden", "64"]
MAZE = "PointMaze_Medium_Diverse_GR-v3"
RUNS = {"flat_small": ["--env", "FetchPush-v4", "--agent", "flat"],
        "hier_small": ["--env", "FetchPush-v4", "--agent", "hier"],
        "hier_capable": ["--env", "FetchPush-v4", "--agent", "hier", "--worker", "capable", "--capable-hidden", "32"],
        "hier_concat": ["--env", MAZE, "--agent", "hier", "--critic", "concat", "--hops", "3"],
        "hier_quadrants": ["--env", MAZE, "--agent", "hier", "--worker", "quadrants", "--reg", "0.5"],
        "flat_quadrants": ["--env", MAZE, "--agent", "flat", "--worker", "quadrants"]}


def source_of(version: str, folder: str) -> str:
    """A path to the mhrl.py of `version` (a file, or a git revision whose mhrl.py is written to folder)."""
    if os.path.isfile(version):
        return os.path.abspath(version)
    text = subprocess.run(["git", "-C", ROOT, "show", f"{version}:mhrl.py"], capture_output=True, text=True)
    if text.returncode != 0:
        raise SystemExit(f"equivalence.py: '{version}' is neither a file nor a git revision with an mhrl.py")
    path = os.path.join(folder, f"mhrl-{version.replace('/', '_')}.py")
    with open(path, "w") as f:
        f.write(text.stdout)
    return path


def sha256_12(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()[:12]


def train(script: str, name: str, folder: str, precision: str) -> subprocess.Popen:
    help_text = subprocess.run([sys.executable, script, "--help"], capture_output=True, text=True, cwd=folder).stdout
    every_epoch = ["--flat-acting-every", "1"] if "--flat-acting-every" in help_text else []
    log = os.path.join(folder, f"{name}-{sha256_12(script)}.csv")
    return subprocess.Popen([sys.executable, script, *RUNS[name], *SCHEDULE, "--precision", precision, *every_epoch,
                             "--log", log],
                            cwd=folder, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def first_difference(old_log: str, new_log: str) -> str | None:
    with open(old_log) as f:
        old = list(csv.DictReader(f))
    with open(new_log) as f:
        new = list(csv.DictReader(f))
    if len(old) != len(new):
        return f"{len(old)} rows against {len(new)}"
    for epoch, (a, b) in enumerate(zip(old, new), 1):
        for key in sorted((set(a) | set(b)) - NOT_COMPARED):
            if key in SETTINGS_COLUMNS and not (key in a and key in b):
                continue
            if a.get(key) != b.get(key):
                return f"epoch {epoch}, {key}: {a.get(key)!r} against {b.get(key)!r}"
    return None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("old", help="an mhrl.py, or a git revision of this repository")
    parser.add_argument("new", help="an mhrl.py, or a git revision of this repository")
    parser.add_argument("--precision", choices=["fp32", "bf16"], default="fp32", help="of every run's products")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        scripts = [source_of(args.old, folder), source_of(args.new, folder)]
        hashes = [sha256_12(s) for s in scripts]
        same = True
        for name in RUNS:  # the two versions side by side, one core each
            runs = [train(script, name, folder, args.precision) for script in scripts]
            for run, script in zip(runs, scripts):
                if run.wait() != 0:
                    raise SystemExit(f"equivalence.py: {name} failed under {script}: "
                                     f"{(run.stderr.read().strip().splitlines() or ['?'])[-1]}")
            difference = first_difference(*(os.path.join(folder, f"{name}-{h}.csv") for h in hashes))
            print(f"{name:15s} {'identical' if difference is None else 'DIFFERENT: ' + difference}", flush=True)
            same &= difference is None
    if not same:
        return 1
    print(f"\nthe same numbers: add this line to results/equivalences.txt\n"
          f"{hashes[0]} {hashes[1]} python results/equivalence.py "
          f"{'--precision bf16 ' if args.precision == 'bf16' else ''}{args.old} {args.new}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
