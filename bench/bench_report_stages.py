"""Where a no-PNG report's model process spends its time: the bank search on 1 or 2 threads,
the shapes prepared on the read-ahead thread or inline, 1 or more rendering processes.

    .venv/bin/python bench/bench_report_stages.py                 # 200 synthetic val shapes
    .venv/bin/python bench/bench_report_stages.py --rounds 3 --search-threads 1,2
    .venv/bin/python bench/bench_report_stages.py --search-threads 2 --prepare thread,inline
    .venv/bin/python bench/bench_report_stages.py --search-threads 2 --workers 1,2

In one process tuned as `xpoint report` is, each round runs `build_report(MODEL, VAL.h5, DIR,
png=False, workers=W)` once per setting (search-thread count, with `xpoint.tuning.side_threads`
pinned to it; where the shapes are prepared; W), alternating, into a fresh folder, with each
stage's function wrapped in a wall-clock counter: the familiarity bank search
(`kth_bank_distance`), the input neighbourhoods (`Neighbours.of`), the whole familiarity
statistics (`compute_scores`), the batched forward pass with them (`_forward_batch`), the
per-shape assembly (`_assemble`) and the preparation of each shape in this process
(`report_prepare.Preparation`, on the read-ahead thread). Stages on different threads overlap,
so the columns do not add up to the wall time; the report's own `explain_seconds` is the time
the model's thread spent explaining. `--prepare thread,inline`: each setting also runs with the
preparation moved onto the model's thread (`_Run._explained` patched to read and prepare each
batch just before explaining it), which shows what the read-ahead thread costs the model's
thread and what it saves. Without `--data`, `xpoint data synth --val S` writes the shapes (seed
0, 2048 points).
"""

from __future__ import annotations

import argparse
import collections
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from _tools import add_report_arguments, wrap_stage

STAGES = (  # (module, attribute path, label)
    ("xpoint.explain.familiarity", "kth_bank_distance", "bank search"),
    ("xpoint.explain.familiarity", "Neighbours.of", "neighbourhoods"),
    ("xpoint.explain.familiarity", "compute_scores", "familiarity, all"),
    ("xpoint.explain.explanation", "_forward_batch", "forward + familiarity"),
    ("xpoint.explain.explanation", "_assemble", "assembly"),
    ("xpoint.reports.report_prepare", "Preparation.__call__", "prepare (read-ahead thread)"),
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_report_arguments(parser)
    parser.add_argument("--search-threads", default="1,2", help="comma list of thread counts")
    parser.add_argument("--prepare", default="thread", help="comma list: thread and/or inline")
    parser.add_argument("--workers", default="1", help="comma list of rendering process counts")
    args = parser.parse_args(argv)
    counts = [int(n) for n in args.search_threads.split(",")]
    modes = args.prepare.split(",")
    workers = [int(w) for w in args.workers.split(",")]
    if not set(modes) <= {"thread", "inline"}:
        parser.error(f"--prepare: thread and/or inline, got {args.prepare!r}")

    from xpoint.tuning import apply

    apply("report")  # before torch and NumPy: the report's threads, wait policy and allocator
    from _fixtures import load_average, synth_split

    import xpoint.tuning as tuning
    from xpoint.reports import report as report_module
    from xpoint.reports.report import build_report
    from xpoint.reports.report_prepare import read_one

    read_ahead = report_module._Run._explained

    def inline(run: Any, todo: list[Any]) -> Any:  # each batch read just before explaining it
        size, recipe = run.batch_size, run.explainer.preparation()
        for batch in (todo[i : i + size] for i in range(0, len(todo), size)):
            yield from run._explain(batch, [(src, read_one(src, recipe)) for src in batch])

    totals: dict[str, float] = collections.defaultdict(float)
    for module, path, label in STAGES:
        wrap_stage(totals, module, path, label, also=("xpoint.explain.explanation",))
    labels = [label for _, _, label in STAGES]
    settings = [(n, mode, w) for n in counts for mode in modes for w in workers]
    walls: dict[tuple[int, str, int], list[float]] = {key: [] for key in settings}
    print(f"model {args.model.name}; {args.shapes} shapes; --no-png; wall s per stage")
    print(
        "| round | search threads | prepare | workers | wall s | explain s | "
        + " | ".join(labels)
        + " | load |"
    )
    print("|---:|---:|---|---:|---:|---:|" + "---:|" * len(labels) + "---:|")
    with tempfile.TemporaryDirectory(prefix="xpoint-bench-stages-") as tmp:
        folder = Path(tmp)
        data = args.data or synth_split(folder, "val", args.shapes)
        for r in range(args.rounds):
            for n, mode, w in settings:
                tuning.side_threads = lambda most=2, n=n: n  # type: ignore[assignment]
                report_module._Run._explained = inline if mode == "inline" else read_ahead
                totals.clear()
                load = load_average()
                t0 = time.perf_counter()
                summary = build_report(
                    args.model, data, folder / f"report-{r}-{n}-{mode}-{w}", limit=args.shapes,
                    png=False, workers=w,
                )  # fmt: skip
                wall = time.perf_counter() - t0
                walls[n, mode, w].append(wall)
                cells = " | ".join(f"{totals[label]:.2f}" for label in labels)
                print(
                    f"| {r} | {n} | {mode} | {w} | {wall:.1f} | {summary.explain_seconds:.2f} | "
                    f"{cells} | {load:.1f} |",
                    flush=True,
                )
    print()
    for n, mode, w in settings:
        print(
            f"search threads {n}, prepare {mode}, {w} workers: median wall "
            f"{statistics.median(walls[n, mode, w]):.2f} s"
        )
    if len(settings) == 2:
        a, b = settings
        wins = sum(y < x for x, y in zip(walls[a], walls[b]))
        print(f"{b} faster than {a} in {wins} of {args.rounds} rounds")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
