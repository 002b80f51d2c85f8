"""A study: train and evaluate a grid of seeds x variants, resumable per cell, and tabulate it.

    spec = load_study("studies/cpu-small.yaml")
    run_study(spec, "runs/study", hooks=StudyHooks(finalize=..., audit=...))
    tables = write_tables(spec, "runs/study")     # study.md + study.json

The YAML (every key but `variants` optional):

    data: data/synth                 # a folder with train.h5 / val.h5 (relative to the cwd)
    make_data: {train: 800, val: 200, seed: 0}   # generate it with xpoint.data.synth if missing
    preset: cpu-small
    set: {train.val_every: 0}        # overrides for every cell (dotted keys)
    seeds: [0, 1, 2]
    threads: 1                       # torch threads per cell
    device: cpu                      # or cuda / auto
    audit: {shapes: 100, stability: false}   # audit each prototype cell on 100 val shapes
    variants:
      proto: {}
      baseline: {set: {model.prototypes: false}}
      proto-pa1: {set: {model.prototypes_per_class: 1}, seeds: [0]}
      ptv3-proto: {preset: ptv3-cpu-small}   # a variant's own preset replaces the study's
    tables:                          # which variants each table compares (optional)
      headline: [baseline, proto]    # the per-class Table 2 layout, mean +- std over seeds
      pa: [proto-pa1, proto]         # the P_a ablation
      backbones: [...]
      multilabel: [...]
      ablations: [...]

A cell is (variant, seed) in `OUT/cells/<variant>/seed<k>/`: `run/` (the training run; resumed
if interrupted), `val.json` (best.pt on val, over the annotated points), `unprojected.json`
(the same run before its final push, prototype runs), `audit.json` (summary) and, last,
`cell.json`, whose presence marks the cell done. Workers claim cells with a lock folder, so
several processes (`--jobs`) share one grid. Variants are *chosen* on the selection holdout the
runs carve from the training split (`selection_score` in the tables); val is for reporting.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from xpoint.errors import UsageError

log = logging.getLogger("xpoint")

TABLE_KINDS = ("headline", "pa", "backbones", "multilabel", "ablations")
_HEADLINE_KEYS = ("mIoU", "mAP", "mAUC", "mIoU_19", "mAP_19", "mAUC_19")


@dataclass(frozen=True)
class Variant:
    name: str
    overrides: dict[str, Any]
    seeds: tuple[int, ...]
    preset: str | None = None
    """The variant's own preset (in place of the study's), e.g. `ptv3-cpu-small` in a
    backbone table."""


@dataclass(frozen=True)
class StudySpec:
    path: Path
    data: Path
    make_data: dict[str, Any] | None
    preset: str | None
    overrides: dict[str, Any]
    seeds: tuple[int, ...]
    threads: int | None
    device: str
    audit_shapes: int
    audit_stability: bool
    variants: tuple[Variant, ...]
    tables: dict[str, list[str]]

    def cells(self) -> list[tuple[Variant, int]]:
        """(variant, seed) in run order: the variants run on every seed first (seed-major, so
        the headline comparison is complete early), then the ablations run on fewer seeds."""
        seeds = sorted({s for v in self.variants for s in v.seeds})
        full = [v for v in self.variants if set(v.seeds) >= set(seeds)]
        rest = [v for v in self.variants if v not in full]
        return [(v, s) for group in (full, rest) for s in seeds for v in group if s in v.seeds]


@dataclass
class StudyHooks:
    """What the study needs from layers above core (the CLI passes them in).

    finalize(best_pt, cfg, data): after training a prototype cell (records its projection).
    audit(best_pt, val_h5, shapes, stability) -> summary dict, or None to skip audits.
    """

    finalize: Callable[[Path, Any, Path], None] | None = None
    audit: Callable[[Path, Path, int, bool], dict[str, Any]] | None = None
    progress: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


def _dotted(mapping: Mapping[str, Any] | None, where: str) -> dict[str, Any]:
    if mapping is None:
        return {}
    if not isinstance(mapping, Mapping):
        raise UsageError(f"{where}: expected a mapping of dotted keys to values")
    return {str(k): v for k, v in mapping.items()}


def load_study(path: str | os.PathLike[str]) -> StudySpec:
    """Read and check a study YAML (module docstring)."""
    from xpoint.config import PRESETS, load_yaml

    path = Path(path)
    raw = load_yaml(path)
    known = {
        "data",
        "make_data",
        "preset",
        "set",
        "seeds",
        "threads",
        "audit",
        "variants",
        "device",
    }
    known |= {"tables", "description"}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise UsageError(f"{path}: unknown key(s) {', '.join(unknown)}")
    seeds = tuple(int(s) for s in raw.get("seeds", [0]))
    variants_raw = raw.get("variants")
    if not isinstance(variants_raw, Mapping) or not variants_raw:
        raise UsageError(f"{path}: `variants` must map names to their settings")
    variants = []
    for name, body in variants_raw.items():
        body = body or {}
        if not isinstance(body, Mapping) or set(body) - {"set", "seeds", "preset"}:
            raise UsageError(f"{path}: variant {name!r} takes only `set`, `seeds` and `preset`")
        v_seeds = tuple(int(s) for s in body.get("seeds", seeds))
        preset = None if body.get("preset") is None else str(body["preset"])
        if preset is not None and preset not in PRESETS:
            raise UsageError(
                f"{path}: variant {name!r}: unknown preset {preset!r}; choose from "
                f"{', '.join(PRESETS)}"
            )
        variants.append(
            Variant(str(name), _dotted(body.get("set"), f"{path}: {name}.set"), v_seeds, preset)
        )
    names = {v.name for v in variants}
    tables = {str(k): [str(x) for x in v] for k, v in (raw.get("tables") or {}).items()}
    for kind, members in tables.items():
        if kind not in TABLE_KINDS:
            raise UsageError(f"{path}: tables.{kind}: choose from {', '.join(TABLE_KINDS)}")
        missing = [m for m in members if m not in names]
        if missing:
            raise UsageError(f"{path}: tables.{kind} names unknown variant(s) {missing}")
    audit = raw.get("audit") or {}
    return StudySpec(
        path=path,
        data=Path(raw.get("data", "data/synth")),
        make_data=dict(raw["make_data"]) if raw.get("make_data") else None,
        preset=raw.get("preset"),
        overrides=_dotted(raw.get("set"), f"{path}: set"),
        seeds=seeds,
        threads=int(raw["threads"]) if raw.get("threads") is not None else None,
        device=str(raw.get("device", "cpu")),
        audit_shapes=int(audit.get("shapes", 0)),
        audit_stability=bool(audit.get("stability", True)),
        variants=tuple(variants),
        tables=tables,
    )


def cell_config(spec: StudySpec, variant: Variant, seed: int) -> Any:
    """The resolved config of one cell: preset (the variant's, else the study's) < study `set` <
    variant `set` < seed."""
    from xpoint.config import resolve_config

    overrides = [f"{k}={json.dumps(v)}" for k, v in {**spec.overrides, **variant.overrides}.items()]
    return resolve_config(variant.preset or spec.preset, None, [*overrides, f"seed={seed}"])


def train_command(spec: StudySpec, variant: Variant, seed: int, run_dir: Path) -> str:
    """The `xpoint train` command that trains the same model as the cell (recorded in its
    checkpoints' provenance)."""
    import shlex

    parts = ["xpoint", "train", "--data", str(spec.data), "--out", str(run_dir)]
    if variant.preset or spec.preset:
        parts += ["--preset", str(variant.preset or spec.preset)]
    for key, value in {**spec.overrides, **variant.overrides}.items():
        parts += ["--set", f"{key}={json.dumps(value)}"]
    parts += ["--seed", str(seed)]
    return " ".join(shlex.quote(p) for p in parts)


def ensure_data(spec: StudySpec) -> Path:
    """The study's data folder, generated first when `make_data` says how and it is missing."""
    folder = spec.data
    if (folder / "train.h5").is_file() and (folder / "val.h5").is_file():
        return folder
    if spec.make_data is None:
        raise UsageError(f"{folder}: no train.h5 / val.h5 (add make_data to {spec.path})")
    from xpoint.data.synth import write_benchmark

    m = spec.make_data
    write_benchmark(
        folder,
        n_train=int(m.get("train", 800)),
        n_val=int(m.get("val", 200)),
        num_points=int(m.get("points", 2048)),
        seed=int(m.get("seed", 0)),
        categories=m.get("categories"),
    )
    return folder


def _cell_dir(out: Path, variant: Variant, seed: int) -> Path:
    return out / "cells" / variant.name / f"seed{seed}"


def _claim(cell: Path) -> bool:
    """Take the cell's lock (a folder holding the owner's pid); steal it from a dead owner."""
    lock = cell / ".lock"
    cell.mkdir(parents=True, exist_ok=True)
    try:
        lock.mkdir()
    except FileExistsError:
        pid_file = lock / "pid"
        try:
            pid = int(pid_file.read_text())
            os.kill(pid, 0)
            return False
        except (OSError, ValueError):
            pass  # the owner is gone: take over
    (lock / "pid").write_text(str(os.getpid()))
    return True


def _release(cell: Path) -> None:
    lock = cell / ".lock"
    for child in lock.glob("*"):
        child.unlink(missing_ok=True)
    try:
        lock.rmdir()
    except OSError:
        pass


def _write_json(path: Path, data: Any) -> None:
    from xpoint.io import write_text

    write_text(path, json.dumps(data, indent=2, allow_nan=False) + "\n")


def _evaluate_file(checkpoint: Path, val_file: Path, batch_size: int) -> dict[str, Any]:
    """A checkpoint on `val_file` over the annotated points (`xpoint evaluate`'s numbers)."""
    from xpoint.checkpoint import checkpoint_config, load_model
    from xpoint.evaluate import AnnotatedPoints, evaluate_model
    from xpoint.metrics import to_json

    model, ckpt = load_model(checkpoint, device="cpu")
    cfg = checkpoint_config(ckpt)
    dataset = AnnotatedPoints(val_file, cfg.data.num_points, cfg.seed)
    try:
        metrics = evaluate_model(model, dataset, batch_size=batch_size, progress=False)
    finally:
        dataset.close()
    return to_json(metrics)


def run_cell(spec: StudySpec, out: Path, variant: Variant, seed: int, hooks: StudyHooks) -> dict:
    """Train (or resume), finalize, evaluate and audit one cell; returns its `cell.json`."""
    from xpoint.train import train

    cell = _cell_dir(out, variant, seed)
    cfg = cell_config(spec, variant, seed)
    data = ensure_data(spec)
    run_dir = cell / "run"
    tic = time.perf_counter()
    summary_file = cell / "train.json"
    if not summary_file.is_file():
        resume = (run_dir / "last.pt").is_file()
        command = train_command(spec, variant, seed, run_dir)
        summary = train(
            cfg,
            data,
            run_dir,
            device=spec.device,
            resume=resume,
            progress=hooks.progress,
            command=command,
        )
        if cfg.model.prototypes and hooks.finalize is not None:
            hooks.finalize(run_dir / "best.pt", cfg, data)
        _write_json(summary_file, summary)
    summary = json.loads(summary_file.read_text())
    val_file = data / "val.h5"
    bs = cfg.train.eval_batch_size
    results: dict[str, Any] = {}
    for name, ckpt in (("val", run_dir / "best.pt"), ("unprojected", run_dir / "unprojected.pt")):
        target = cell / f"{name}.json"
        if ckpt.is_file() and not target.is_file():
            _write_json(target, _evaluate_file(ckpt, val_file, bs))
        if target.is_file():
            results[name] = json.loads(target.read_text())
    audit_file = cell / "audit.json"
    if cfg.model.prototypes and spec.audit_shapes > 0 and hooks.audit is not None:
        if not audit_file.is_file():
            _write_json(
                audit_file,
                hooks.audit(run_dir / "best.pt", val_file, spec.audit_shapes, spec.audit_stability),
            )
        results["audit"] = json.loads(audit_file.read_text())
    record = {
        "variant": variant.name,
        "seed": seed,
        "overrides": variant.overrides,
        "best_epoch": summary.get("best_epoch"),
        "selection_split": summary.get("selection_split"),
        "selection": summary.get("best"),
        "train_seconds": summary.get("seconds"),
        "seconds": round(time.perf_counter() - tic, 1),
        **results,
    }
    _write_json(cell / "cell.json", record)
    return record


def run_study(spec: StudySpec, out: str | os.PathLike[str], hooks: StudyHooks) -> list[str]:
    """Run every cell not done yet and not claimed by another worker; returns the cells run."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if spec.threads is not None:
        import torch

        torch.set_num_threads(spec.threads)
    ensure_data(spec)
    done = []
    for variant, seed in spec.cells():
        cell = _cell_dir(out, variant, seed)
        if (cell / "cell.json").is_file() or not _claim(cell):
            continue
        try:
            if not (cell / "cell.json").is_file():
                log.info("study cell %s seed %d", variant.name, seed)
                run_cell(spec, out, variant, seed, hooks)
                done.append(f"{variant.name}/seed{seed}")
        finally:
            _release(cell)
    return done


# --- tables -------------------------------------------------------------------------------------


def load_cells(spec: StudySpec, out: str | os.PathLike[str]) -> dict[str, list[dict[str, Any]]]:
    """variant -> the finished cells' records, in seed order."""
    out = Path(out)
    cells: dict[str, list[dict[str, Any]]] = {}
    for variant, seed in sorted(spec.cells(), key=lambda c: c[1]):
        path = _cell_dir(out, variant, seed) / "cell.json"
        if path.is_file():
            cells.setdefault(variant.name, []).append(json.loads(path.read_text()))
    return cells


def _stats(values: Sequence[Any]) -> dict[str, Any]:
    """mean, sample std (n - 1; 0 for one value), n, and the values, ignoring None."""
    xs = [float(v) for v in values if v is not None and not math.isnan(float(v))]
    if not xs:
        return {"mean": None, "std": None, "n": 0, "values": []}
    mean = sum(xs) / len(xs)
    std = math.sqrt(sum((x - mean) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else 0.0
    return {"mean": mean, "std": std, "n": len(xs), "values": xs}


def _audit_numbers(audit: Mapping[str, Any] | None) -> dict[str, Any]:
    if not audit:
        return {}
    counts, means = audit.get("counts", {}), audit.get("means", {})
    faith = (audit.get("faithfulness") or {}).get("overall", {})
    defined = counts.get("consistency_defined") or 0
    return {
        "purity": means.get("purity"),
        "dead": counts.get("dead"),
        "duplicate_clusters": counts.get("duplicate_clusters"),
        "redundant": counts.get("redundant"),
        "flat": counts.get("flat"),
        "consistent_share": (counts.get("consistent", 0) / defined) if defined else None,
        "deletion_area": (faith.get("deletion") or {}).get("area"),
        "insertion_area": (faith.get("insertion") or {}).get("area"),
        "shapes": (audit.get("data") or {}).get("shapes"),
    }


def aggregate(cells: Mapping[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Per variant: mean / std over seeds of the headline metrics (val), the selection score,
    the unprojected model's metrics, per-class aIoU / AP / AUC, and the audit numbers."""
    out: dict[str, Any] = {}
    for name, records in cells.items():
        entry: dict[str, Any] = {"seeds": [r["seed"] for r in records]}
        for key in _HEADLINE_KEYS:
            entry[key] = _stats([(r.get("val") or {}).get(key) for r in records])
            entry[f"unprojected_{key}"] = _stats(
                [(r.get("unprojected") or {}).get(key) for r in records]
            )
        entry["selection_score"] = _stats(
            [_selection_score(r.get("selection") or {}) for r in records]
        )
        per_class: dict[str, dict[str, Any]] = {}
        rows = {**((records[0].get("val") or {}).get("per_class") or {})}
        for cls in rows:
            per_class[cls] = {
                k: _stats(
                    [
                        ((r.get("val") or {}).get("per_class") or {}).get(cls, {}).get(k)
                        for r in records
                    ]
                )
                for k in ("aIoU", "AP", "AUC")
            }
        if (records[0].get("val") or {}).get("no_label"):
            per_class["no_label"] = {
                k: _stats([((r.get("val") or {}).get("no_label") or {}).get(k) for r in records])
                for k in ("aIoU", "AP", "AUC")
            }
        entry["per_class"] = per_class
        audits = [_audit_numbers(r.get("audit")) for r in records]
        if any(audits):
            keys = sorted({k for a in audits for k in a})
            entry["audit"] = {k: _stats([a.get(k) for a in audits]) for k in keys}
        out[name] = entry
    return out


def _selection_score(selection: Mapping[str, Any]) -> float | None:
    if selection.get("mIoU") is None or selection.get("mAP") is None:
        return None
    return 0.5 * (selection["mIoU"] + selection["mAP"])


def _pm(stat: Mapping[str, Any] | None, scale: float = 100.0, digits: int = 1) -> str:
    if not stat or stat.get("mean") is None:
        return "-"
    return f"{scale * stat['mean']:.{digits}f} ± {scale * stat['std']:.{digits}f}"


def summary_table(agg: Mapping[str, Any], names: Sequence[str]) -> list[str]:
    """Markdown: per variant mean ± std over seeds (val, annotated points) of both averages,
    the selection score (holdout), and projection's cost (unprojected mIoU)."""
    lines = [
        "| variant | seeds | mIoU | mAP | mAUC | mIoU (19) | mAP (19) | mAUC (19) "
        "| selection score (holdout) | mIoU before final push |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in names:
        e = agg.get(name)
        if e is None:
            lines.append(f"| {name} | 0 | (not run) | | | | | | | |")
            continue
        cols = [_pm(e[k]) for k in _HEADLINE_KEYS]
        lines.append(
            f"| {name} | {len(e['seeds'])} | "
            + " | ".join(cols)
            + f" | {_pm(e['selection_score'])} | {_pm(e['unprojected_mIoU'])} |"
        )
    return lines


def per_class_table(agg: Mapping[str, Any], names: Sequence[str]) -> list[str]:
    """Markdown in the paper's Table 2 layout: a row per affordance (+ No Label and both
    averages), per variant mIoU / mAP / mAUC as mean ± std over seeds."""
    from xpoint.affordances import AFFORDANCES

    present = [n for n in names if n in agg]
    head = "| Affordance | " + " | ".join(f"{n} mIoU | {n} mAP | {n} mAUC" for n in present) + " |"
    lines = [head, "|---|" + "---|" * (3 * len(present))]
    classes = [*AFFORDANCES, "no_label"]
    for cls in classes:
        cells = []
        for n in present:
            row = agg[n]["per_class"].get(cls)
            cells += [_pm((row or {}).get(k)) for k in ("aIoU", "AP", "AUC")]
        label = "No Label" if cls == "no_label" else cls.replace("_", " ").capitalize()
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    for label, keys in (
        ("**Average** (18)", ("mIoU", "mAP", "mAUC")),
        ("**Average** (19 rows)", ("mIoU_19", "mAP_19", "mAUC_19")),
    ):
        cells = [_pm(agg[n][k]) for n in present for k in keys]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def audit_table(agg: Mapping[str, Any], names: Sequence[str]) -> list[str]:
    """Markdown: the audit summary per prototype variant (mean ± std over seeds)."""
    lines = [
        "| variant | shapes | purity | dead | duplicate clusters | flat | consistent share "
        "| deletion area | insertion area |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in names:
        a = (agg.get(name) or {}).get("audit")
        if not a:
            continue

        def f(key: str, scale: float = 1.0, digits: int = 2, a: Mapping = a) -> str:
            return _pm(a.get(key), scale, digits)

        lines.append(
            f"| {name} | {f('shapes', 1, 0)} | {f('purity')} | {f('dead', 1, 1)} | "
            f"{f('duplicate_clusters', 1, 1)} | {f('flat', 1, 1)} | {f('consistent_share')} | "
            f"{f('deletion_area', 1, 3)} | {f('insertion_area', 1, 3)} |"
        )
    return lines


def write_tables(
    spec: StudySpec, out: str | os.PathLike[str], command: str | None = None
) -> dict[str, Any]:
    """Write `OUT/study.md` and `OUT/study.json` from the finished cells; returns the JSON."""
    from xpoint.io import write_text

    out = Path(out)
    cells = load_cells(spec, out)
    agg = aggregate(cells)
    every = [v.name for v in spec.variants]
    md = [
        f"# Study `{spec.path.name}`",
        "",
        "Numbers are on **val** over the annotated points (`xpoint evaluate`), mean ± sample std "
        "over the seeds that finished, in %. Variants are compared for *selection* on the "
        "holdout carved from the training split (the selection score: mean of its mIoU and "
        "mAP); val is only reported. (18) averages the 18 affordances; (19 rows) is the "
        "paper's mean with No Label.",
        "",
    ]
    if command:
        md += ["Made with:", "", "```bash", command, "```", ""]
    md += ["## All variants", "", *summary_table(agg, every), ""]
    titles = {
        "headline": "Per class (Table 2 layout)",
        "pa": "Prototypes per class (P_a)",
        "backbones": "Backbones",
        "multilabel": "Multi-label (the benchmark's task)",
        "ablations": "Schedule and health ablations",
    }
    for kind in TABLE_KINDS:
        names = spec.tables.get(kind)
        if not names:
            continue
        md += [f"## {titles[kind]}", ""]
        md += per_class_table(agg, names) if kind == "headline" else summary_table(agg, names)
        md.append("")
    audit_lines = audit_table(agg, every)
    if len(audit_lines) > 2:
        md += ["## Prototype audit of best.pt (val)", "", *audit_lines, ""]
    result = {"study": str(spec.path), "command": command, "variants": agg, "cells": cells}
    write_text(out / "study.md", "\n".join(md) + "\n")
    write_text(out / "study.json", json.dumps(result, indent=2, allow_nan=False) + "\n")
    return result


__all__ = [
    "StudyHooks",
    "StudySpec",
    "Variant",
    "aggregate",
    "cell_config",
    "load_study",
    "run_study",
    "write_tables",
]
