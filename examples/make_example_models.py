"""Ship the example models from a finished cpu-small study and write examples/README.md from it.

    python examples/make_example_models.py --study runs/study-cpu-small [--data data/synth] \
        [--audit docs/audit-shipped.json docs/audit-shipped-200.json]

Copies cell `proto/seed0`'s best.pt to `examples/models/xpointnet_pn2_synth.pt` and its baseline
twin `baseline/seed0` to `examples/models/baseline_pn2_synth.pt`, writes the baseline's
`xpoint evaluate --json` output beside it, copies the study tables to `docs/study-cpu-small.md`
/ `.json`, and renders `examples/README.md`: every number in it is read from those files or
measured here by `xpoint evaluate`'s code, none is typed by hand.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
STUDY_FILE = ROOT / "studies" / "cpu-small.yaml"
MODELS = ROOT / "examples" / "models"
SHIPPED = MODELS / "xpointnet_pn2_synth.pt"
BASELINE = MODELS / "baseline_pn2_synth.pt"
BASELINE_JSON = MODELS / "baseline_pn2_synth.json"
STUDY_CMD = "xpoint study studies/cpu-small.yaml --out runs/study-cpu-small --jobs 2"


def _ship(run: Path, target: Path, spec: Any, variant: str | None, seed: int) -> dict[str, Any]:
    """Copy a run's best.pt (a study cell's when `variant` is given), making sure its provenance
    names the `xpoint train` command that makes it."""
    from xpoint.checkpoint import load_checkpoint, write_checkpoint_dict
    from xpoint.runtime import file_sha256
    from xpoint.study import train_command

    best = run / "best.pt"
    ckpt = load_checkpoint(best)
    prov = dict(ckpt.get("provenance") or {})
    if variant is not None:
        v = next(x for x in spec.variants if x.name == variant)
        prov["command"] = prov.get("command") or train_command(spec, v, seed, Path("runs/pn2"))
        prov["study"] = {"config": "studies/cpu-small.yaml", "cell": f"{variant}/seed{seed}"}
    ckpt["provenance"] = prov
    projection = ckpt.get("projection")
    if isinstance(projection, dict) and not projection.get("source_checkpoint"):
        projection["source_checkpoint"] = {"path": str(best), "sha256": file_sha256(best)}
    write_checkpoint_dict(target, ckpt)
    return ckpt


def _evaluate(model: Path, val: Path) -> dict[str, Any]:
    """`xpoint evaluate MODEL --data VAL --json` (over the annotated points)."""
    from xpoint.checkpoint import checkpoint_config, load_model
    from xpoint.evaluate import AnnotatedPoints, evaluate_model
    from xpoint.metrics import to_json

    net, ckpt = load_model(model, device="cpu")
    cfg = checkpoint_config(ckpt)
    dataset = AnnotatedPoints(val, cfg.data.num_points, cfg.seed)
    try:
        metrics = to_json(evaluate_model(net, dataset, batch_size=16, progress=False))
    finally:
        dataset.close()
    metrics["checkpoint"] = _rel(model)
    metrics["data"] = str(val)
    metrics["baseline"] = not cfg.model.prototypes
    metrics["backbone"] = cfg.model.backbone
    return metrics


def _from_cell(cell: Path, model: Path, val: Path, baseline: bool) -> dict[str, Any]:
    """The study's evaluation of a cell's best.pt on val (the code of `xpoint evaluate`), with
    the keys `xpoint evaluate --json` adds."""
    metrics = json.loads((cell / "val.json").read_text())
    metrics["checkpoint"] = _rel(model)
    metrics["data"] = str(val)
    metrics["baseline"] = baseline
    from xpoint.checkpoint import load_checkpoint

    metrics["backbone"] = load_checkpoint(model)["config"]["model"]["backbone"]
    return metrics


def _rel(path: Path) -> str:
    path = path.resolve()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def _num(x: Any) -> str:
    return "-" if x is None else f"{x:.3f}"


def _pct(x: Any) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def _pm(stat: dict[str, Any]) -> str:
    if not stat or stat.get("mean") is None:
        return "-"
    return f"{100 * stat['mean']:.1f} ± {100 * stat['std']:.1f}"


def _last_health(run: Path) -> dict[str, Any] | None:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return json.loads(lines[-1]).get("health") if lines else None


def _audit_with_flat(path: Path) -> dict[str, Any] | None:
    """The audit summary of the shipped model plus its flat count (sigma >= 1, `xpoint.health`),
    which the audit does not report."""
    from xpoint.checkpoint import load_model
    from xpoint.health import FLAT_SIGMA

    if not path.is_file():
        return None
    audit = json.loads(path.read_text())
    model, _ = load_model(SHIPPED, device="cpu")
    audit["counts"]["flat"] = int((model.prototypes.sigma.detach() >= FLAT_SIGMA - 1e-6).sum())
    return audit


def _train_shapes(cfg: dict[str, Any]) -> str:
    """'the first 400' or 'all' of the training split, from a run's config."""
    limit = cfg["data"]["max_train_shapes"]
    return "all" if limit is None else f"the first {limit}"


def _recipe_words(cfg: dict[str, Any]) -> str:
    """The prototype part of a run's recipe, in words, from its config."""
    model, loss, train = cfg["model"], cfg["loss"], cfg["train"]
    cluster = {
        "paper": "the paper's cluster loss",
        "per_prototype": "a per-prototype cluster loss",
        "per_point": "ProtoPNet's per-point cluster loss (every point towards its best own "
        "prototype)",
    }[loss["cluster_form"]]
    parts = [
        "a linear add-on layer between backbone and prototypes" if model["add_on"] else "",
        "anchors started on training points of their class (farthest-point sampled per class)"
        if train["init_anchors"] == "data"
        else "",
        "mu fixed at 1 (each density peaks at its anchor)" if not model["learn_mu"] else "",
        f"the head initialised at +{model['head_init']:g} / -{model['head_init'] / 2:g}",
        f"{cluster} and the separation loss"
        if loss["cluster"] or loss["separation"]
        else "CE + Dice only (the paper's cluster and separation terms at weight 0)",
    ]
    sigma = " and each prototype's sigma" if train["last_layer_sigma"] else ""
    if train.get("last_layer_add_on"):
        sigma += (
            " and the add-on layer, every anchor tied to its source point (the add-on's output "
            "there), so the model stays projected"
        )
        if train.get("last_layer_purity"):
            sigma += f", with the soft support purity at weight {train['last_layer_purity']:g}"
    push = "every anchor onto its max-cosine training point of its class"
    if train.get("push_select", "nearest") in ("pure", "alive"):
        push = (
            "each class's anchors onto distinct training points of the class whose nearest "
            "points in other training shapes most often carry the class, the audit's purity "
            "scored on a sample of whole training shapes"
        )
        if train["push_select"] == "alive":
            push += (
                ", then every prototype that would be dead on that sample moved onto a "
                "distinct point of its class it wins (`train.push_select: alive`)"
            )
        else:
            push += " (`train.push_select: pure`)"
    elif train.get("push_select", "nearest") == "distinct":
        push += (
            ", except that a prototype landing on or within cosine 0.95 of another prototype's "
            "point of its class goes onto a distinct point of the class the others leave "
            "uncovered (`train.push_select: distinct`)"
        )
    return (
        "Prototypes: "
        + ", ".join(x for x in parts if x)
        + f"; after the last epoch a push ({push}, `{train['push_refit']}` refit) and "
        f"{train['last_layer_epochs']} epochs of the "
        f"head{sigma} (backbone frozen; lr {train['last_layer_lr']:g}, L1 on off-class "
        "weights)."
    )


def _row(name: str, m: dict[str, Any]) -> str:
    keys = ("mIoU", "mAP", "mAUC", "mIoU_19", "mAP_19", "mAUC_19")
    return f"| {name} | " + " | ".join(_pct(m.get(k)) for k in keys) + " |"


def _audit_row(audit: dict[str, Any]) -> str:
    c, m = audit["counts"], audit["means"]
    faith = (audit.get("faithfulness") or {}).get("overall", {})
    defined = c.get("consistency_defined") or 0
    share = f"{c['consistent'] / defined:.2f}" if defined else "-"
    return (
        f"| {audit['data']['shapes']} | {m['purity']:.3f} | {c['dead']} | "
        f"{c['duplicate_clusters']} ({c['redundant']}) | {c.get('flat', '-')} | "
        f"{c['consistent']}/{defined} ({share}) | "
        f"{_num((faith.get('deletion') or {}).get('area'))} | "
        f"{_num((faith.get('insertion') or {}).get('area'))} |"
    )


def _audit_lines(audits: list[dict[str, Any]]) -> list[str]:
    if not audits:
        return ["(no audit file given)"]
    return [
        "| shapes | mean purity | dead | duplicate clusters (redundant) | flat (σ ≥ 1) "
        "| consistent | deletion area | insertion area |",
        "|---|---|---|---|---|---|---|---|",
        *(_audit_row(a) for a in audits),
    ]


def _rare_classes(val: Path, shapes: int, top_k: int = 10) -> int:
    """How many of the 19 classes occur in fewer than `top_k` of the first `shapes` val shapes
    (any of the file's points), which caps their prototypes' purity below 1."""
    import h5py

    from xpoint.affordances import NUM_AFFORDANCES
    from xpoint.data.transforms import multiclass_targets

    with h5py.File(val, "r") as f:
        target = multiclass_targets(f["labels"][:shapes])
    present = [(target == c).any(1).sum() for c in range(NUM_AFFORDANCES + 1)]
    return sum(int(n) < top_k for n in present)


def _audit_command(audit: dict[str, Any]) -> str:
    n = audit["data"]["shapes"]
    out = "runs/audit-shipped" if n == 100 else f"runs/audit-shipped-{n}"
    return (
        "xpoint audit examples/models/xpointnet_pn2_synth.pt --data data/synth/val.h5 "
        f"--limit {n} --out {out}"
    )


def render(ctx: dict[str, Any]) -> str:
    """examples/README.md from the measured numbers in `ctx`."""
    p, b, u = ctx["shipped"], ctx["baseline"], ctx["unprojected"]
    agg = ctx["study"]["variants"]
    health = ctx["health"] or {}
    check = ctx["self_check"]
    lines = [
        "# Examples",
        "",
        "Generated by `python examples/make_example_models.py --study runs/study-cpu-small` from"
        " the study's output and `xpoint evaluate`; do not edit by hand.",
        "",
        "| file | what it is |",
        "|---|---|",
        f"| `models/xpointnet_pn2_synth.pt` | the shipped example model: prototypical PointNet++ "
        f"(SSG, half width, D 64, 57 prototypes = 3 per class of 19, 512 input points), "
        f"multi-class, trained on the synthetic benchmark with the prototype schedule (push at the "
        f"end + last-layer phase, so it is projected), {ctx['proto_source']} "
        f"({ctx['sizes']['shipped'] / 1e6:.1f} MB) |",
        f"| `models/baseline_pn2_synth.pt` | its baseline twin (same backbone and recipe, the "
        f"benchmark's plain head, no prototypes), {ctx['base_source']} "
        f"({ctx['sizes']['baseline'] / 1e6:.1f} MB) |",
        "| `models/baseline_pn2_synth.json` | the baseline's `xpoint evaluate --json` output on "
        "`data/synth/val.h5` |",
        "| `shapes/` | six demo shapes in six formats (`make_shapes.py` makes them); `demo.sh` "
        "explains each with the shipped model |",
        "| `make_example_models.py` | ships the two models from a study and writes this file |",
        "| `models/up_axis_synth.pt` | the up-axis classifier `--up auto` uses "
        "(`xpoint.orientation`), trained on the synthetic training split by "
        "`make_up_model.py` (its docstring has the command, the held-out accuracy and the time) |",
        "",
        "## Reproduce the example models",
        "",
        "From the repository root, with the package installed (`make setup`). `data/` and `runs/`"
        " are outputs; nothing there is committed.",
        "",
        "```bash",
        "export OMP_NUM_THREADS=1      # one thread per process was faster on the shared machine",
        "xpoint data synth --out data/synth --train 800 --val 200 --seed 0",
        STUDY_CMD,
        *([ctx["command"]] if ctx["proto_run"] else []),
        *([ctx["base_command"]] if ctx["base_run"] else []),
        "python examples/make_example_models.py --study runs/study-cpu-small"
        + (f" --proto-run {ctx['proto_run']}" if ctx["proto_run"] else "")
        + (f" --base-run {ctx['base_run']}" if ctx["base_run"] else ""),
        "```",
        "",
        "Each model is what one `xpoint train` makes; the shipped one is",
        "",
        "```bash",
        ctx["command"],
        "```",
        "",
        "and its baseline twin",
        "",
        "```bash",
        ctx["base_command"],
        "```",
        "",
        "(recorded in the checkpoints' provenance, with the thread count they ran at: "
        f"{ctx['threads']}; at another count floating-point sums run in another order and the "
        "weights differ in their last bits). The recipe: PointNet++ SSG at width 0.5, "
        "D = 64, 512 points, AdamW lr 2e-3 with "
        "cosine decay, batch 16, jitter 0.01, shuffle and up-axis rotation, the stable Dice; "
        f"{ctx['epochs']} epochs on {ctx['train_shapes']} training shapes, of which 10 % per "
        f"category are held out for selection. {ctx['recipe']} best.pt is picked on the "
        "selection holdout by the mean of mIoU and mAP; val is not used for any choice "
        "([docs/recipe-search.md](../docs/recipe-search.md) has the single-seed runs, on their "
        "selection holdouts, that chose the recipe).",
        "",
        "## Validation metrics (measured)",
        "",
        "On the 200 shapes of `data/synth/val.h5`, over their 2048 annotated points (the models "
        "predict on their 512-point sample; each point takes its nearest sampled point's scores),"
        " the benchmark's protocol (`xpoint.metrics`); mIoU is the benchmark's aIoU. (18) is the "
        "mean over the 18 affordances, (19) the paper's mean of its 19 rows with No Label. These "
        "are synthetic shapes: the numbers say the pipeline learns, they are not comparable with "
        "the paper's 3D-AffordanceNet tables.",
        "",
        "| model | mIoU (18) | mAP (18) | mAUC (18) | mIoU (19) | mAP (19) | mAUC (19) |",
        "|---|---|---|---|---|---|---|",
        _row("baseline (`baseline_pn2_synth.pt`)", b),
        _row("prototypical before the final push (`unprojected.pt` of the same run)", u),
        _row("**shipped**: prototypical, projected (`xpointnet_pn2_synth.pt`)", p),
        "",
        f"Over the study's seeds ({', '.join(map(str, agg['proto']['seeds']))}; mean ± sample "
        "std; [docs/study-cpu-small.md](../docs/study-cpu-small.md) has every table):",
        "",
        "| variant | seeds | mIoU (18) | mAP (18) | mAUC (18) | mIoU (19) | mAP (19) | mAUC (19) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in ("baseline", "proto"):
        e = agg.get(name)
        if e:
            keys = ("mIoU", "mAP", "mAUC", "mIoU_19", "mAP_19", "mAUC_19")
            lines.append(
                f"| {name} | {len(e['seeds'])} | " + " | ".join(_pm(e[k]) for k in keys) + " |"
            )
    lines += [
        "",
        "The per-class table, as `xpoint evaluate examples/models/xpointnet_pn2_synth.pt --data "
        "data/synth/val.h5 --compare examples/models/baseline_pn2_synth.pt` prints it:",
        "",
        "```",
        ctx["table"],
        "```",
        "",
        "## Prototype health and audit of the shipped model",
        "",
        f"At the end of training, on the {ctx['selection_shapes']}-shape selection holdout "
        "(`metrics.jsonl`, "
        "`xpoint.health`: dead = the most active prototype on < 1 % of its class's points): "
        f"{health.get('dead', '-')} dead of {health.get('prototypes', '-')}, "
        f"{health.get('duplicate_clusters', '-')} duplicate clusters, {health.get('flat', '-')} "
        f"flat, purity estimate {health.get('purity') or 0:.2f}.",
        "",
        *(f"`{_audit_command(a)}`" for a in ctx["audits"]),
        "",
        *_audit_lines(ctx["audits"]),
        "",
        "Purity averages, per prototype, its top 10 audited shapes (`--top-k`): a class present "
        "in fewer than 10 of the audited shapes caps its prototypes' purity at that count / 10: "
        + "; ".join(
            f"{ctx['rare'][n]} of the 19 classes are in fewer than 10 of the first {n} val shapes"
            for n in sorted(ctx["rare"])
        )
        + ".",
        "",
        "## The self-check (why the recorded numbers are the model's own)",
        "",
        "A `best.pt` trained on the synthetic benchmark records a *self-check*: its metrics on 20 "
        "shapes that `xpoint.data.synth.generate_split` makes from a recorded seed (the data's "
        "seed + 1 000 003, split `val`, 2048 points, all 23 categories), plus the sha256 of those "
        "shapes. `tests/xpoint/test_example_model.py` regenerates them, re-evaluates the shipped "
        "file and checks it reproduces what the file records. The shipped model's self-check "
        f"(on its 512-point input): mIoU {_pct(check.get('mIoU'))}, mAP {_pct(check.get('mAP'))}, "
        f"mAUC {_pct(check.get('mAUC'))}. By hand:",
        "",
        "```bash",
        'python -c "from xpoint.self_check import verify_self_check as v; \\',
        "print(v('examples/models/xpointnet_pn2_synth.pt'))\"",
        "```",
        "",
        "## Time (measured on this project's machine: 2 CPU cores, two cells at a time)",
        "",
        "| cell | wall time of `xpoint train` (s) |",
        "|---|---|",
        *[f"| {k} | {v} |" for k, v in ctx["times"].items()],
        "",
    ]
    return "\n".join(lines)


def _verdict(agg: dict[str, Any]) -> str:
    """Which of the two wins on each mean over seeds (both averages), in words."""
    words = []
    for key in ("mIoU", "mAP", "mAUC", "mIoU_19", "mAP_19", "mAUC_19"):
        p = (agg.get("proto") or {}).get(key, {}).get("mean")
        b = (agg.get("baseline") or {}).get(key, {}).get("mean")
        if p is not None and b is not None:
            words.append(f"{key} {'≥' if p >= b else '<'}")
    return "Prototypical vs baseline, mean over seeds: " + ", ".join(words) + "."


def _readme_section(ctx: dict[str, Any]) -> None:
    """Fill the README's example-model section between its markers."""
    readme = ROOT / "README.md"
    text = readme.read_text()
    begin = "<!-- example-model:begin (written by examples/make_example_models.py) -->"
    end = "<!-- example-model:end -->"
    a, b = text.index(begin) + len(begin), text.index(end)
    p, base = ctx["shipped"], ctx["baseline"]
    agg = ctx["study"]["variants"]
    audits = ctx["audits"]
    seeds = agg.get("proto", {}).get("seeds", [])
    body = [
        "",
        "`examples/models/xpointnet_pn2_synth.pt` is the prototypical PointNet++ (SSG, `cpu-small`"
        " recipe with the prototype schedule, so it is projected) trained on the synthetic "
        "benchmark; `examples/models/baseline_pn2_synth.pt` is its baseline twin (same backbone "
        f"and recipe, the benchmark's head, {ctx['base_source']}); "
        f"the prototypical one is {ctx['proto_source']}; "
        "[examples/README.md](examples/README.md) has the commands, the per-class table, the "
        "audit and the times, [docs/study-cpu-small.md](docs/study-cpu-small.md) the study. On "
        "the 200 synthetic val shapes (all 2048 annotated points): shipped mIoU "
        f"{_pct(p['mIoU'])} / mAP {_pct(p['mAP'])} / mAUC {_pct(p['mAUC'])} (19-row means "
        f"{_pct(p['mIoU_19'])} / {_pct(p['mAP_19'])} / {_pct(p['mAUC_19'])}) against the "
        f"baseline's {_pct(base['mIoU'])} / {_pct(base['mAP'])} / {_pct(base['mAUC'])} "
        f"({_pct(base['mIoU_19'])} / {_pct(base['mAP_19'])} / {_pct(base['mAUC_19'])}). Over "
        f"the study's seeds {', '.join(map(str, seeds))} (its cells: {ctx['epochs']} epochs on "
        f"{ctx['train_shapes']} training shapes): prototypical mIoU / mAP / mAUC "
        f"{_pm(agg['proto']['mIoU'])} / {_pm(agg['proto']['mAP'])} / "
        f"{_pm(agg['proto']['mAUC'])}, baseline "
        f"{_pm((agg.get('baseline') or {}).get('mIoU', {}))} / "
        f"{_pm((agg.get('baseline') or {}).get('mAP', {}))} / "
        f"{_pm((agg.get('baseline') or {}).get('mAUC', {}))} (study cells). {_verdict(agg)}",
    ]
    for audit in audits:
        c = audit["counts"]
        body.append(
            f"`xpoint audit` on {audit['data']['shapes']} val shapes: mean purity "
            f"{audit['means']['purity']:.2f}, {c['dead']} dead, {c['duplicate_clusters']} "
            f"duplicate clusters, {c['consistent']}/{c['consistency_defined']} consistent."
        )
    body.append(
        "These are synthetic shapes: the numbers say the pipeline learns, they are not "
        "comparable with the paper's 3D-AffordanceNet tables."
    )
    readme.write_text(text[:a] + "\n".join(body) + "\n" + text[b:])


def main() -> int:
    from xpoint.self_check import verify_self_check
    from xpoint.study import load_study
    from xpoint.tables import format_table

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", required=True, type=Path, help="the finished study folder")
    ap.add_argument("--data", default=ROOT / "data" / "synth", type=Path)
    ap.add_argument(
        "--audit",
        nargs="+",
        default=[ROOT / "docs" / "audit-shipped.json", ROOT / "docs" / "audit-shipped-200.json"],
        type=Path,
        help="audit.json files of the shipped model (`xpoint audit --limit N`), one row each",
    )
    ap.add_argument(
        "--evaluate",
        action="store_true",
        help="re-run xpoint evaluate on both models instead of reading the study's val.json",
    )
    ap.add_argument(
        "--proto-run",
        type=Path,
        default=None,
        help="ship this run's best.pt instead of the study's proto/seed0 (an `xpoint train` "
        "run of the same recipe with other settings, e.g. another push refit)",
    )
    ap.add_argument(
        "--base-run",
        type=Path,
        default=None,
        help="ship this run's best.pt as the baseline twin instead of the study's baseline/seed0 "
        "(the --proto-run's twin: the same command with --baseline)",
    )
    args = ap.parse_args()
    spec = load_study(STUDY_FILE)
    cells = args.study / "cells"
    proto_cell, base_cell = cells / "proto" / "seed0", cells / "baseline" / "seed0"
    proto_run = args.proto_run if args.proto_run is not None else proto_cell / "run"
    _ship(proto_run, SHIPPED, spec, None if args.proto_run else "proto", 0)
    base_run = args.base_run if args.base_run is not None else base_cell / "run"
    _ship(base_run, BASELINE, spec, None if args.base_run else "baseline", 0)
    val = args.data / "val.h5"
    if args.evaluate:  # measure again; by default the study's own evaluation of the cells
        shipped, baseline = _evaluate(SHIPPED, val), _evaluate(BASELINE, val)
    else:
        shipped = (
            _from_cell(proto_cell, SHIPPED, val, baseline=False)
            if args.proto_run is None
            else _evaluate(SHIPPED, val)
        )
        baseline = (
            _from_cell(base_cell, BASELINE, val, baseline=True)
            if args.base_run is None
            else _evaluate(BASELINE, val)
        )
    BASELINE_JSON.write_text(json.dumps(baseline, indent=2) + "\n")
    unprojected = (
        json.loads((proto_cell / "unprojected.json").read_text())
        if args.proto_run is None
        else _evaluate(proto_run / "unprojected.pt", val)
    )
    docs = ROOT / "docs"
    for ext in ("md", "json"):
        shutil.copyfile(args.study / f"study.{ext}", docs / f"study-cpu-small.{ext}")
    study = json.loads((args.study / "study.json").read_text())
    check = verify_self_check(SHIPPED)
    assert check["max_abs_diff"] < 1e-3 and check["same_data"], check
    from xpoint.checkpoint import load_checkpoint

    times = {}
    if args.proto_run is not None:
        log = [json.loads(x) for x in (proto_run / "metrics.jsonl").read_text().splitlines()]
        times[f"{args.proto_run} (sum of epochs)"] = round(sum(r["seconds"] for r in log), 1)
    if args.base_run is not None:
        log = [json.loads(x) for x in (args.base_run / "metrics.jsonl").read_text().splitlines()]
        times[f"{args.base_run} (sum of epochs)"] = round(sum(r["seconds"] for r in log), 1)
    for cell in sorted(cells.glob("*/seed*")):
        summary = cell / "train.json"
        if summary.is_file():
            times[f"{cell.parent.name}/{cell.name}"] = json.loads(summary.read_text())["seconds"]
    shipped_ckpt = load_checkpoint(SHIPPED)
    audits = [a for a in map(_audit_with_flat, args.audit) if a is not None]
    ctx = {
        "shipped": shipped,
        "baseline": baseline,
        "unprojected": unprojected,
        "study": study,
        "health": _last_health(proto_run),
        "proto_source": "cell `proto/seed0` of `studies/cpu-small.yaml`"
        if args.proto_run is None
        else f"`{args.proto_run}` (an `xpoint train` run outside the study, "
        f"{shipped_ckpt['config']['train']['epochs']} epochs on "
        f"{_train_shapes(shipped_ckpt['config'])} training shapes; its command is "
        "in examples/README.md)",
        "recipe": _recipe_words(shipped_ckpt["config"]),
        "proto_run": str(args.proto_run) if args.proto_run is not None else None,
        "base_run": str(args.base_run) if args.base_run is not None else None,
        "base_command": load_checkpoint(BASELINE)["provenance"]["command"],
        "base_source": "cell `baseline/seed0` of `studies/cpu-small.yaml`"
        if args.base_run is None
        else f"`{args.base_run}` (the same command with `--baseline`)",
        "train_shapes": _train_shapes(shipped_ckpt["config"]),
        "selection_shapes": shipped_ckpt["provenance"]["data"]["selection"]["selection_shapes"],
        "self_check": check["recorded"],
        "table": format_table(baseline, shipped),
        "command": shipped_ckpt["provenance"]["command"],
        "threads": ", ".join(
            f"{name} {load_checkpoint(path)['provenance'].get('torch_threads', '?')}"
            for name, path in (("shipped", SHIPPED), ("baseline", BASELINE))
        ),
        "study_dir": str(args.study),
        "epochs": shipped_ckpt["config"]["train"]["epochs"],
        "audits": audits,
        "rare": {n: _rare_classes(val, n) for n in sorted({a["data"]["shapes"] for a in audits})},
        "sizes": {"shipped": SHIPPED.stat().st_size, "baseline": BASELINE.stat().st_size},
        "times": times,
    }
    (ROOT / "examples" / "README.md").write_text(render(ctx) + "\n")
    _readme_section(ctx)
    print("wrote", SHIPPED, BASELINE, BASELINE_JSON, "examples/README.md, docs/study-cpu-small.*")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
