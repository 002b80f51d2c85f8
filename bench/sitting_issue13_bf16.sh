#!/usr/bin/env bash
# Issue 13's bf16 target in one sitting: bf16 against fp32 for PointNet++ MSG, DGCNN and
# ptv3-cpu-small, training at B=8 before / after the bf16 training-path changes (interleaved,
# best of 3 rounds), then inference at B=1 and B=8 (the changes do not touch inference), at the
# default 2 threads. Every step prints the time and the load average.
#
#   bash bench/sitting_issue13_bf16.sh [BEFORE_TREE]   # default /tmp/h13_before (`git worktree
#                                                      #   add --detach /tmp/h13_before df1d5c1`)
set -euo pipefail
cd "$(dirname "$0")/.."
BEFORE=${1:-/tmp/h13_before}
PY=${PY:-.venv/bin/python}
export PYTHONPATH=$PWD
stamp() { echo; echo "## $1 ($(date -u +%H:%M:%S) UTC, load average $(cut -d' ' -f1-3 /proc/loadavg))"; echo; }

stamp "training at B=8: before / after, fp32 / bf16, 3 interleaved rounds"
echo '`'"$PY bench/bench_precision.py --backbones pointnet2_msg,dgcnn,ptv3-cpu-small --runs train:8 --seconds 3 --rounds 3 --baseline-tree $BEFORE --markdown"'`'
$PY bench/bench_precision.py --backbones pointnet2_msg,dgcnn,ptv3-cpu-small --runs train:8 \
    --seconds 3 --rounds 3 --baseline-tree "$BEFORE" --markdown

stamp "inference at B=1 and B=8, fp32 / bf16, 2 interleaved rounds"
echo '`'"$PY bench/bench_precision.py --backbones pointnet2_msg,dgcnn,ptv3-cpu-small --runs infer:1,infer:8 --seconds 2 --rounds 2 --markdown"'`'
$PY bench/bench_precision.py --backbones pointnet2_msg,dgcnn,ptv3-cpu-small \
    --runs infer:1,infer:8 --seconds 2 --rounds 2 --markdown
stamp "end"
