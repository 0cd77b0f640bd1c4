#!/usr/bin/env bash
# The runs behind results/: two at a time, one torch thread each (a two-core machine).
#
#   bash results/run.sh [JOBS_FILE]      # default: results/jobs.txt
#
# Each line of the jobs file is "<log path relative to results/> <mhrl.py flags>". A run writes its
# CSV there and a checkpoint under runs/; a run whose checkpoint exists is resumed, so the script
# can be started again after an interruption and only finishes what is missing. Each finished
# run's log is committed at once. The batch runs a copy of mhrl.py taken at its start, so editing
# mhrl.py while it runs changes none of its runs.
set -uo pipefail
cd "$(dirname "$0")/.."
jobs_file="${1:-results/jobs.txt}"
mkdir -p runs
snapshot="runs/mhrl-$(basename "$jobs_file" .txt).py"
cp mhrl.py "$snapshot"
export snapshot

run_one() {
  local log="$1"; shift
  local name="${log%.csv}"; name="${name//\//-}"
  local checkpoint="runs/$name.pt"
  mkdir -p "results/$(dirname "$log")"
  if [[ -f "$checkpoint" ]]; then
    python "$snapshot" --resume "$checkpoint" --log "results/$log" --threads 1 > "runs/$name.out" 2>&1
  else
    python "$snapshot" "$@" --threads 1 --log "results/$log" --save "$checkpoint" > "runs/$name.out" 2>&1
  fi
  local status=$?
  (
    flock 9
    git add "results/$log" && git commit -q -m "results: $log (exit $status)" -- "results/$log"
  ) 9> runs/.git-lock
}
export -f run_one

grep -v '^\s*#' "$jobs_file" | grep -v '^\s*$' | xargs -P 2 -L 1 bash -c 'run_one "$@"' _
