"""How long `xpoint project` takes against one forward pass over the same shapes, with this
checkout and an older one.

    .venv/bin/python bench/bench_project.py                       # 1,000 synthetic train shapes
    .venv/bin/python bench/bench_project.py --old /tmp/old --shapes 1000 --threads 1 --rounds 2

Per checkout and round, in fresh processes, interleaved (new, old, new, old, ...):

* **one forward pass**: a process tuned as `xpoint project` is (`xpoint.tuning.apply`) loads
  the model and the projection set as `xpoint project` does (`ShapeDataset` at the model's
  point count) and runs every batch of `--batch-size` shapes through the model once
  (`torch.inference_mode`), timed in the process (wall and CPU seconds of the loop: reading,
  resampling and the forward passes);
* **project (in process)**: the same process then runs `xpoint.explain.projection.
  project_prototypes` on a fresh copy of the model (timed the same way);
* **xpoint project**: the exact command `python -m xpoint project MODEL --data TRAIN.h5 --out
  OUT.pt --overwrite -q --batch-size B` as a whole process (start-up and writing included).

The ratio is project / one forward pass (in process). With `--old ROOT` the two projected
checkpoints are compared: the weights and the `projection` record (its creation time and
paths aside) must be identical. Without `--data`, `xpoint data synth --train S` writes the
shapes (seed 0, 2048 points). Default model: the shipped example (projected already;
projecting it again costs the same).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

from _fixtures import ROOT, checkouts, load_average, run_in, synth_split, thread_env

_INNER = r"""
import copy, json, sys, time
from xpoint import tuning
tuning.apply("project")  # what `xpoint project` runs with (allocator, wait policy, threads)
import torch
from xpoint.checkpoint import load_model
from xpoint.data.h5 import ShapeDataset
from xpoint.explain.projection import project_prototypes
from torch.utils.data import DataLoader
model, ckpt = load_model(sys.argv[1])
batch = int(sys.argv[3])
fresh = copy.deepcopy(model)
data = ShapeDataset(sys.argv[2], num_points=int(ckpt["config"]["data"]["num_points"]))
model.eval()
w0, c0 = time.perf_counter(), time.process_time()
for b in DataLoader(data, batch_size=batch, num_workers=0):
    with torch.inference_mode():
        model(b["points"].float())
forward = (time.perf_counter() - w0, time.process_time() - c0)
data = ShapeDataset(sys.argv[2], num_points=int(ckpt["config"]["data"]["num_points"]))  # no
w0, c0 = time.perf_counter(), time.process_time()  # resampling indices cached by the first pass
project_prototypes(fresh, data, top_k=5, batch_size=batch, progress=False)
project = (time.perf_counter() - w0, time.process_time() - c0)
print(json.dumps({"shapes": len(data), "forward": forward, "project": project,
                  "threads": torch.get_num_threads()}))
"""


def _plain(obj: Any) -> Any:
    """A comparable form of a checkpoint: tensors as (dtype, shape, bytes), no creation times."""
    import torch

    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items() if k not in ("created", "path", "provenance")}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, torch.Tensor):
        return (str(obj.dtype), tuple(obj.shape), obj.contiguous().numpy().tobytes())
    return obj


def _same_checkpoints(a: Path, b: Path) -> bool:
    import torch

    docs = [torch.load(p, map_location="cpu", weights_only=True) for p in (a, b)]
    keys = ("state_dict", "projection")
    return all(_plain(docs[0].get(k)) == _plain(docs[1].get(k)) for k in keys)


def main(argv: list[str] | None = None) -> int:
    """Run the rounds and print a Markdown table (or JSON with --json)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--model", type=Path, default=ROOT / "examples/models/xpointnet_pn2_synth.pt"
    )
    parser.add_argument("--data", type=Path, default=None, help="a labelled .h5 split")
    parser.add_argument("--shapes", type=int, default=1000, help="synthetic shapes to write")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--old", type=Path, default=None, help="an older checkout to compare")
    parser.add_argument("--threads", default="default", help="default or N (OMP_NUM_THREADS)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = parser.parse_args(argv)
    model = args.model.resolve()
    rows: list[dict[str, Any]] = []
    same = None
    with tempfile.TemporaryDirectory(prefix="xpoint-bench-project-") as tmp:
        folder = Path(tmp)
        data = args.data or synth_split(folder, "train", args.shapes)
        env = thread_env(args.threads)
        batch = str(args.batch_size)
        for r in range(args.rounds):
            for name, root in checkouts(args.old):
                load = load_average()
                inner = json.loads(
                    run_in(root, ["-c", _INNER, str(model), str(data), batch], env)[1]
                    .stdout.strip()
                    .splitlines()[-1]
                )
                out = folder / f"{name}.pt"
                cmd = ["-m", "xpoint", "project", str(model), "--data", str(data)]
                cmd += ["--out", str(out), "--overwrite", "-q", "--batch-size", batch]
                wall, proc = run_in(root, cmd, env)
                rows.append(
                    {
                        "round": r,
                        "code": name,
                        "threads": args.threads,
                        "torch_threads": inner["threads"],
                        "shapes": inner["shapes"],
                        "forward_wall_s": inner["forward"][0],
                        "forward_cpu_s": inner["forward"][1],
                        "project_wall_s": inner["project"][0],
                        "project_cpu_s": inner["project"][1],
                        "cli_wall_s": wall,
                        "cli_cpu_s": proc.cpu_s,
                        "load_average_1min": load,
                        "command": "xpoint " + " ".join(cmd[2:]),
                    }
                )
        if args.old is not None:
            same = _same_checkpoints(folder / "new.pt", folder / "old.pt")
    result = {"rows": rows, "projected_checkpoints_identical": same}
    if args.json:
        json.dump(result, sys.stdout, indent=2)
        print()
        return 0
    print(f"model {model.name}; command: {rows[0]['command']}")
    print(
        "| code | round | threads | shapes | one forward pass: wall s; CPU s | project in "
        "process: wall s; CPU s | ratio (wall; CPU) | xpoint project: wall s; CPU s | load |"
    )
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['code']} | {r['round']} | {r['threads']} ({r['torch_threads']}) | {r['shapes']} "
            f"| {r['forward_wall_s']:.1f}; {r['forward_cpu_s']:.1f} "
            f"| {r['project_wall_s']:.1f}; {r['project_cpu_s']:.1f} "
            f"| {r['project_wall_s'] / r['forward_wall_s']:.2f}; "
            f"{r['project_cpu_s'] / r['forward_cpu_s']:.2f} "
            f"| {r['cli_wall_s']:.1f}; {r['cli_cpu_s']:.1f} | {r['load_average_1min']:.1f} |"
        )
    if same is not None:
        print(f"projected checkpoints identical (weights, projection record): {same}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
