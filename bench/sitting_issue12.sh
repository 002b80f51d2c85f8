#!/usr/bin/env bash
# Issue 12's "done when" in one sitting: explain (one shape as a whole process, 20 shapes in one
# process), report (200 val shapes, with and without PNGs, 1 and 2 workers, and the two worker
# counts interleaved), audit (200 shapes)
# and projection (1,000 training shapes) against the previous code where it changed. Run on an
# otherwise idle machine; every step prints the time and the load average.
#
#   bash bench/sitting_issue12.sh [BEFORE_TREE] [PROJECTION_SET]
#       BEFORE_TREE     default /tmp/before05 (`git worktree add --detach /tmp/before05 a740ed5`,
#                       xpoint 0.4.0)
#       PROJECTION_SET  default /tmp/proj1000/train.h5 (`xpoint data synth --out /tmp/proj1000
#                       --train 1000 --val 10 --seed 0`)
set -euo pipefail
cd "$(dirname "$0")/.."
BEFORE=${1:-/tmp/before05}
SET=${2:-/tmp/proj1000/train.h5}
PY=${PY:-.venv/bin/python}
stamp() { echo; echo "## $1 ($(date -u +%H:%M:%S) UTC, load average $(cut -d' ' -f1-3 /proc/loadavg))"; echo; }
run() { echo '`'"$*"'`'; echo; "$@"; }

stamp "projection, 1,000 training shapes, new and old interleaved"
run $PY bench/bench_project.py --data "$SET" --old "$BEFORE" --rounds 2
stamp "explain, one shape as a whole process and 20 shapes in one process"
run $PY bench/bench_explain.py --old "$BEFORE" --repeat 5 --shapes 20
stamp "report, 200 val shapes"
run $PY bench/bench_report.py --shapes 200 --threads default
stamp "report, 200 val shapes, 1 and 2 workers interleaved"
run $PY bench/bench_report_workers.py --rounds 3
run $PY bench/bench_report_workers.py --rounds 3 --no-png
stamp "audit, 200 val shapes"
run $PY bench/bench_audit.py --shapes 200
stamp "end"
