"""The shipped agents: their files, made from the runs' checkpoints, and their cards.

    python results/agents/cards.py export RUNS_DIR        # each agent file from its run's checkpoint
    python results/agents/cards.py                        # evaluate each agent file, write cards.csv and README's table
    python results/agents/cards.py --check                # evaluate each again and compare with cards.csv

Which run each agent is was fixed before any trained (jobs.txt here): seed 3 of its Figure 3 method.
A card evaluates the agent file with `python mhrl.py --eval FILE --threads 1`: the deterministic
episodes of --seed 0 (100: the jobs' --eval-episodes), in the precision the agent trained in, with
a Wilson 95% interval, and names the CPU: its bf16 engine (AMX, AVX512-BF16 or emulated) and its
model. On another CPU model, even of the same engine, a product may round otherwise in its last bit
(results/README.md, "Precision"), so an episode or two may end otherwise.
"""
from __future__ import annotations

import csv
import datetime
import math
import os
import platform
import re
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.dirname(HERE)
ROOT = os.path.dirname(RESULTS)
sys.path[:0] = [RESULTS, ROOT]
import jobs  # noqa: E402  (results/jobs.py)
import mhrl  # noqa: E402

# agent file -> (the jobs file that trained it, its log there): seed 3 of Figure 3's methods.
AGENTS = {
    "fetchpush_hier": ("agents/jobs.txt", "fetchpush_hier.csv"),
    "fetchpush_flat": ("agents/jobs.txt", "fetchpush_flat.csv"),
    "pointmaze_hier": ("agents/jobs.txt", "pointmaze_hier.csv"),
    "pickandplace_hier": ("fig3/jobs.txt", "pickandplace/hier_reg1/seed3.csv"),
    "slide_hier": ("fig3/jobs.txt", "slide/hier_reg1/seed3.csv"),
    "eggrotate_hier": ("fig3/jobs.txt", "eggrotate/hier_reg1/seed3.csv"),
}
CARDS = os.path.join(HERE, "cards.csv")
README = os.path.join(HERE, "README.md")


def job_of(name: str) -> jobs.Job:
    jobs_file, log = AGENTS[name]
    return next(j for j in jobs.read_jobs(os.path.join(RESULTS, jobs_file)) if j.log == log)


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95% for z = 1.96)."""
    p = successes / n
    centre, half = (p + z * z / (2 * n)) / (1 + z * z / n), z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def evaluate(path: str) -> tuple[float, int]:
    """(success rate, episodes) that `mhrl.py --eval path --threads 1` prints."""
    command = [sys.executable, os.path.join(ROOT, "mhrl.py"), "--eval", path, "--threads", "1"]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"cards.py: {' '.join(command[1:])} failed: {done.stderr.strip().splitlines()[-1:]}")
    found = re.search(r"success rate ([0-9.]+) over (\d+) episodes", done.stdout)
    return float(found.group(1)), int(found.group(2))


def bf16_engine() -> str:
    flags = mhrl.cpu_flags()
    return "AMX" if "amx_bf16" in flags else "AVX512-BF16" if "avx512_bf16" in flags else "emulated"


def cpu_model() -> str:
    """The CPU's vendor, family and model as Linux lists them ('AuthenticAMD family 26 model 2'), or
    what Python's platform module names elsewhere. oneDNN may block a product's sums otherwise on
    another model (it sizes its blocks to the caches), so one file's episodes are exact on one model."""
    fields = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                fields.setdefault(key.strip(), value.strip())
    except OSError:
        return platform.processor() or platform.machine()
    return f"{fields.get('vendor_id', '?')} family {fields.get('cpu family', '?')} model {fields.get('model', '?')}"


def card(name: str) -> dict:
    path = os.path.join(HERE, f"{name}.pt")
    state = mhrl.load_checkpoint(path)
    success, episodes = evaluate(path)
    low, high = wilson(round(success * episodes), episodes)
    job, s = job_of(name), state["settings"]
    return {"agent": name, "env": s["env"], "method": f"{s['agent']}, {s['worker']} worker"
            + (f", lambda={s['reg'] if s['reg'] is not None else 1:g}" if s["agent"] == "hier" else ""),
            "seed": s["seed"], "epochs": state["training"]["epoch"], "env_steps": state["training"]["env_steps"],
            "success": f"{success:.2f}", "ci_low": f"{low:.2f}", "ci_high": f"{high:.2f}",
            "eval_episodes": episodes, "precision": s["precision"], "bf16_engine": bf16_engine(),
            "cpu": cpu_model(),
            "file_mb": f"{os.path.getsize(path) / 1e6:.1f}",
            "trained_by": state["provenance"]["code_sha256"], "evaluated_by": mhrl.code_provenance()["code_sha256"],
            "date": datetime.date.today().isoformat(),
            "command": f"python mhrl.py {' '.join(job.flags)} --save RUN.pt --threads 1"}


def export(runs_dir: str) -> None:
    """Each agent file from its run's checkpoint (RUNS_DIR/<jobs folder>/<job name>.pt), once the run
    has trained all its epochs."""
    for name in AGENTS:
        job = job_of(name)
        checkpoint = os.path.join(runs_dir, job.experiment, job.name + ".pt")
        if not os.path.exists(checkpoint):
            print(f"{name}: no checkpoint {checkpoint} yet")
            continue
        trained = mhrl.load_checkpoint(checkpoint)["training"]["epoch"]
        if trained < job.epochs:  # a run still training: its agent is not the one the rule names
            print(f"{name}: {checkpoint} has trained {trained} of its {job.epochs} epochs; not exported")
            continue
        if mhrl.main(["--export-agent", checkpoint, os.path.join(HERE, f"{name}.pt")]) != 0:
            raise SystemExit(1)


def table(cards: list[dict]) -> str:
    rows = ["| agent | env | method | budget | success [95% CI] | evaluated in | trained by / evaluated by | file |",
            "|---|---|---|---|---|---|---|---|"]
    for c in cards:
        rows.append(f"| [`{c['agent']}.pt`]({c['agent']}.pt) | {c['env']} | {c['method']}, seed {c['seed']} | "
                    f"{c['epochs']} epochs, {int(c['env_steps']) // 1000}k env steps | **{c['success']}** "
                    f"[{c['ci_low']}, {c['ci_high']}], {c['eval_episodes']} episodes | {c['precision']} ({c['bf16_engine']}, {c['cpu']}), {c['date']} | "
                    f"`{c['trained_by']}` / `{c['evaluated_by']}` | {c['file_mb']} MB |")
    rows += ["", "The commands that trained them (`--log` beside `--save`):", ""]
    rows += [f"- `{c['agent']}`: `{c['command']}`" for c in cards]
    return "\n".join(rows)


def main(argv: list[str]) -> int:
    if argv[:1] == ["export"]:
        export(argv[1] if len(argv) > 1 else os.path.expanduser("~/mhrl-runs"))
        return 0
    present = [n for n in AGENTS if os.path.exists(os.path.join(HERE, f"{n}.pt"))]
    if "--check" in argv:
        with open(CARDS) as f:
            saved = {row["agent"]: row for row in csv.DictReader(f)}
        wrong = 0
        for name in present:
            success, _ = evaluate(os.path.join(HERE, f"{name}.pt"))
            same = f"{success:.2f}" == saved[name]["success"]
            print(f"{name}: {success:.2f}, card {saved[name]['success']} ({'same' if same else 'DIFFERENT'})")
            wrong += not same
        return 1 if wrong else 0
    cards = [card(name) for name in present]
    mhrl.write_csv(CARDS, cards)
    with open(README) as f:
        text = f.read()
    start, end = text.index("<!-- cards -->") + len("<!-- cards -->"), text.index("<!-- /cards -->")
    with open(README, "w") as f:
        f.write(text[:start] + "\n" + table(cards) + "\n" + text[end:])
    print(table(cards))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
