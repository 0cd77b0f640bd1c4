#!/usr/bin/env bash
# The measurements behind --precision auto's rule on AVX512-BF16 (mhrl.resolve_precision): fp32 and
# bf16 side by side, each pair in one run of results/speed.py, at the authors' batch (1024) and the
# laptop preset's (256), with 2 torch threads (a laptop) and 1 (the results runner). Wants the machine
# to itself. Output: avx512_rule.txt.
set -e
cd "$(dirname "$0")/../../.."
echo "date: $(date -u +%F), $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores;" \
     "mhrl.py $(sha256sum mhrl.py | cut -c1-12) (commit $(git rev-parse --short HEAD))"
for b in 256 1024; do
  echo "\$ python results/speed.py --threads 1 --batch-size $b | tail -3"
  python results/speed.py --threads 1 --batch-size $b | tail -3
done
echo "\$ python results/speed.py --epoch PointMaze_Medium_Diverse_GR-v3 --threads 2 -- --preset laptop"
python results/speed.py --epoch PointMaze_Medium_Diverse_GR-v3 --threads 2 -- --preset laptop
echo "\$ python results/speed.py --epoch FetchPush-v4 --threads 2"
python results/speed.py --epoch FetchPush-v4 --threads 2
for b in 64 128; do
  echo "\$ python results/speed.py --threads 2 --batch-size $b | tail -3"
  python results/speed.py --threads 2 --batch-size $b | tail -3
done
