"""Where a projection's time goes beyond one forward pass: CPU seconds per stage, one process.

    OMP_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python bench/bench_project_stages.py --data TRAIN.h5
    OMP_NUM_THREADS=1 PYTHONPATH=/tmp/old .venv/bin/python bench/bench_project_stages.py ...

The code measured is the one `PYTHONPATH` names (this checkout or an older one). In a process
tuned as `xpoint project` is, it times one forward pass over the set (read, resample, model;
`bench_project.py`'s "one forward pass"), then `project_prototypes` on a fresh copy of the
model with each stage's function wrapped in a CPU-time counter: pass 1, the refit pass (its
statistics and fits apart), the "after" pass, the records, the familiarity calibration (its
statistics apart) and every running top-k update. A stage a checkout does not have is left
out. Prints a Markdown table; with one thread the CPU seconds are the work itself.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

from _tools import ROOT, wrap_stage

STAGES = (  # (module, attribute path, label)
    ("xpoint.explain.projection", "_pass_before", "pass 1 (before)"),
    ("xpoint.explain.projection", "_refit_unless_keep", "refit pass, all"),
    ("xpoint.models.refit", "RefitStatistics.update", "refit: statistics"),
    ("xpoint.models.refit", "RefitStatistics.fit", "refit: fits"),
    ("xpoint.explain.projection", "_pass_after", "after pass"),
    ("xpoint.explain.projection", "_prototype_records", "records"),
    ("xpoint.explain.projection", "calibrate_on_dataset", "familiarity calibration"),
    ("xpoint.explain.familiarity", "compute_scores", "calibration: statistics"),
    ("xpoint.models.topk", "RunningTopK.update", "running top-k updates"),
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--model", type=Path, default=ROOT / "examples/models/xpointnet_pn2_synth.pt"
    )
    parser.add_argument("--data", type=Path, required=True, help="a labelled .h5 split")
    parser.add_argument("--batch-size", type=int, default=16)
    args = parser.parse_args(argv)
    from xpoint import tuning

    tuning.apply("project")
    import torch
    from torch.utils.data import DataLoader

    from xpoint.checkpoint import load_model
    from xpoint.data.h5 import ShapeDataset

    totals: dict[str, float] = {}
    for module, path, label in STAGES:
        wrap_stage(totals, module, path, label, clock=time.process_time)
    from xpoint.explain.projection import project_prototypes

    model, ckpt = load_model(args.model)
    points = int(ckpt["config"]["data"]["num_points"])
    fresh = copy.deepcopy(model)
    model.eval()
    start = time.process_time()
    for batch in DataLoader(ShapeDataset(args.data, num_points=points), batch_size=args.batch_size):
        with torch.inference_mode():
            model(batch["points"].float())
    forward = time.process_time() - start
    data = ShapeDataset(args.data, num_points=points)  # no resampling cache from the pass above
    start = time.process_time()
    project_prototypes(fresh, data, top_k=5, batch_size=args.batch_size, progress=False)
    project = time.process_time() - start
    code = sys.modules["xpoint"].__file__
    print(f"code {code}; {len(data)} shapes; torch threads {torch.get_num_threads()}")
    print("| stage | CPU s |")
    print("|---|---:|")
    print(f"| one forward pass | {forward:.2f} |")
    print(f"| project_prototypes | {project:.2f} (ratio {project / forward:.2f}) |")
    for _, _, label in STAGES:
        if label in totals:
            print(f"| {label} | {totals[label]:.2f} |")
    beyond = project - totals.get("pass 1 (before)", 0.0)
    print(f"| beyond pass 1 | {beyond:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
