#!/bin/bash
# A FetchPush epoch at the authors' schedule (hierarchy, small worker), bf16, 2 threads: the hand-written
# shards (mhrl.py at a955996, --vector auto = shards) against Gymnasium's SyncVectorEnv (this mhrl.py).
cd "$(dirname "$0")/../../.." && git show a955996:mhrl.py > /tmp/mhrl_a955996.py
echo "date: $(date -u '+%Y-%m-%d %H:%M UTC')"; echo "machine: $(lscpu | grep 'Model name' | sed 's/ \+/ /g'), $(nproc) cores"
echo "--- before: python /tmp/mhrl_a955996.py --benchmark FetchPush-v4 --precision bf16 --threads 2"
python /tmp/mhrl_a955996.py --benchmark FetchPush-v4 --precision bf16 --threads 2
echo "--- after: python results/speed.py --epoch FetchPush-v4 --threads 2 -- --precision bf16 (mhrl.py $(sha256sum ./mhrl.py | cut -c1-12))"
python ./results/speed.py --epoch FetchPush-v4 --threads 2 -- --precision bf16
echo finished
