#!/usr/bin/env bash
# Regenerate the pictures in the README from the shipped example model:
#   bash docs/make_images.sh
# (needs the package installed, `make setup`, and Debian's chromium for the screenshots)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
MODEL=examples/models/xpointnet_pn2_synth.pt
OUT=${IMAGES_OUT:-demo-out/images}
mkdir -p "$OUT" docs/images
$PY -m xpoint data synth --out "$OUT/synth" --train 0 --val 40 --seed 7 --overwrite >/dev/null
$PY -m xpoint explain "$MODEL" examples/shapes/mug.npy --out "$OUT/mug" --overwrite -q >/dev/null
cp "$OUT/mug/explanation.png" docs/images/explanation_mug.png
$PY -m xpoint report "$MODEL" --data "$OUT/synth/val.h5" --out "$OUT/report" --limit 12 \
    --overwrite -q >/dev/null
status=0
$PY -m xpoint audit "$MODEL" --data "$OUT/synth/val.h5" --out "$OUT/audit" --overwrite -q \
    >/dev/null || status=$?
[ "$status" = 0 ] || [ "$status" = 3 ] || exit "$status"
$PY - "$OUT" <<'PY'
import sys
from pathlib import Path

from xpoint.reports.browser import screenshot

out = Path(sys.argv[1])
screenshot(out / "report" / "index.html", "docs/images/report_index.png", size=(1280, 1500))
first = sorted((out / "report" / "shapes").glob("*.html"))[0]
screenshot(first, "docs/images/report_shape.png", size=(1280, 1800))
screenshot(out / "audit" / "audit.html", "docs/images/audit.png", size=(1280, 2200))
PY
# the numbers the README's mug caption quotes (the check of tests/explain/test_explanation.py)
OMP_NUM_THREADS=1 $PY - "$MODEL" <<'PY'
import sys

from xpoint.affordances import AFFORDANCES
from xpoint.checkpoint import load_model
from xpoint.data.synth import generate_shape
from xpoint.explain import explain_shape

model, ckpt = load_model(sys.argv[1])
mug = generate_shape("Mug", 9001, num_points=2048)  # examples/make_shapes.py's mug
expl = explain_shape(model, ckpt, mug.points, name="mug")
handle = mug.part_id == 1
grasp = expl.predicted == AFFORDANCES.index("grasp")
print(f"mug: {100 * handle[grasp].mean():.1f} % of the grasp points on the handle, "
      f"{100 * grasp[handle].mean():.1f} % of the handle grasp")
PY
echo "README pictures written to docs/images/"
