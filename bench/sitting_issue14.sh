#!/usr/bin/env bash
# Issue 14's figures in one sitting: `xpoint train` epochs before / after the CLI tuning (item 1),
# the backbone training table against the same sitting's matmul rate, and the profile of what is
# left. Run on an otherwise idle machine; every step prints the time and the load average.
#
#   bash bench/sitting_issue14.sh [BEFORE_TREE]   # default /tmp/h14_before (`git worktree add
#                                                 #   --detach /tmp/h14_before d33dc02`)
set -euo pipefail
cd "$(dirname "$0")/.."
BEFORE=${1:-/tmp/h14_before}
PY=${PY:-.venv/bin/python}
stamp() { echo; echo "## $1 ($(date -u +%H:%M:%S) UTC, load average $(cut -d' ' -f1-3 /proc/loadavg))"; echo; }

stamp "xpoint train epochs: before (d33dc02), untuned, default, --threads 1"
echo '`'"$PY bench/bench_train.py --before $BEFORE --configs before,untuned,default,threads1 --settings small,ssg --rounds 2 --train 32 --val 8 --epochs 1"'`'
$PY bench/bench_train.py --before "$BEFORE" --configs before,untuned,default,threads1 \
    --settings small,ssg --rounds 2 --train 32 --val 8 --epochs 1

stamp "backbone training at B=8, 2 threads, against the matmul rate"
echo '`'"$PY bench/bench_models.py --backbones pointnet2_msg,pointnet2_ssg,dgcnn --models backbone --batch-sizes 8 --modes train --threads 2 --repeat 2 --seconds 2 --mm-seconds 3 --markdown"'`'
$PY bench/bench_models.py --backbones pointnet2_msg,pointnet2_ssg,dgcnn --models backbone \
    --batch-sizes 8 --modes train --threads 2 --repeat 2 --seconds 2 --mm-seconds 3 --markdown

stamp "profile of one training step (what is left)"
echo '`'"$PY bench/bench_models.py --backbones pointnet2_ssg,dgcnn --models backbone --batch-sizes 8 --modes train --threads 2 --seconds 3 --mm-seconds 2 --profile 25"'`'
$PY bench/bench_models.py --backbones pointnet2_ssg,dgcnn --models backbone --batch-sizes 8 \
    --modes train --threads 2 --seconds 3 --mm-seconds 2 --profile 25
stamp "end"
