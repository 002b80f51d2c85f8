"""Pilot: train more prototypes per class than shipped, keep the best ones (ProtoPNet's pruning).

    python studies/prune_pilot.py runs/hi/Q5s0 --keep 3 --first alive+add_on --then add_on

RUN is an `xpoint train` folder of a prototype model with `unprojected.pt` and P_a prototypes
per class (more than `--keep`). Its unprojected model is pushed onto the run's push set and the
last-layer phase `--first` runs (`push_variants.py`'s variant syntax); then every prototype is
audited on the push set (training shapes: its purity and consistency, `xpoint.explain.audit`),
the `--keep` prototypes of each class with the highest purity + consistency are kept (the
others removed from the prototype layer and the head: a P_a = `--keep` model) and the
last-layer phase `--then` runs again on the kept ones. Both models are judged as in
`push_variants.py`, on `--unseen` shapes of the training file the run never trained on,
selected on or pushed onto. Nothing reads val.
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path
from typing import Any

import torch
from push_variants import consistency, open_run, variant_config

from xpoint import prototype_schedule as schedule
from xpoint.config import replace
from xpoint.evaluate import evaluate_model
from xpoint.health import prototype_health
from xpoint.models.xpointnet import build_model


def kept_prototypes(model: Any, dataset: Any, keep: int) -> tuple[list[int], Any]:
    """The `keep` prototypes of each class with the highest audit purity + consistency on
    `dataset` (ties: the lower index), in index order; also the audit's table."""
    from xpoint.explain.audit import audit_model

    res = audit_model(
        model, dataset, batch_size=32, stability=False, faithfulness=False, suppression=False
    )
    table = res.table
    score = table["purity"].fillna(0.0) + table["consistency"].fillna(0.0)
    cls = model.prototypes.prototype_class.tolist()
    chosen: list[int] = []
    for c in sorted(set(cls)):
        members = [j for j in range(len(cls)) if cls[j] == c]
        members.sort(key=lambda j: (-float(score.iloc[j]), j))
        chosen += sorted(members[:keep])
    return sorted(chosen), table


def pruned(model: Any, keep: list[int], per_class: int) -> Any:
    """A copy of `model` with only the prototypes `keep` (grouped by class, `per_class` each):
    the same backbone and add-on, their anchors, mu and sigma, and their head columns."""
    cfg = replace(model.cfg, prototypes_per_class=per_class)
    out = build_model(cfg)
    index = torch.as_tensor(keep, dtype=torch.long)
    state = {}
    for key, value in model.state_dict().items():
        if key.startswith("prototypes.") and value.ndim >= 1:
            value = value.index_select(0, index)
        elif key in ("head.weight",):
            value = value.index_select(1, index)
        elif key == "head.prototype_class":
            value = value.index_select(0, index)
        state[key] = value
    out.load_state_dict(state)
    if not torch.equal(out.prototypes.prototype_class, model.prototypes.prototype_class[index]):
        raise SystemExit("pruned: the kept prototypes are not grouped by class")
    out.class_names = model.class_names
    return out


def row(name: str, model: Any, unseen: Any, sources: Any) -> str:
    h = prototype_health(model, unseen, batch_size=32, sources=sources)
    mean, good, counted = consistency(model, unseen)
    m = evaluate_model(model, unseen, batch_size=32, progress=False)
    scores = " | ".join(f"{100 * m[k]:.1f}" for k in ("mIoU", "mAP", "mAUC"))
    return (
        f"| {name} | {model.prototypes.num_prototypes} | {scores} | {h['purity']:.3f} | "
        f"{mean:.3f} | {good}/{counted} | {h['dead']} | {h['duplicates']} | {h['flat']} |"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--data", type=Path, default=Path("data/synth"))
    ap.add_argument("--keep", type=int, default=3)
    ap.add_argument("--first", default="alive+add_on")
    ap.add_argument("--then", default="add_on", help="last-layer options after the pruning")
    ap.add_argument("--unseen", default="400:800")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    cfg, model, push_set, _, unseen, (lo, hi) = open_run(
        args.run, args.data, args.unseen, args.threads
    )
    print(f"{args.run}: pushed onto {len(push_set)} shapes; health on shapes {lo}-{hi - 1}\n")
    print(
        "| model | prototypes | mIoU | mAP | mAUC | purity | consistency | consistent | dead | "
        "duplicate clusters | flat |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---|---|---|---|")
    first = variant_config(cfg, args.first)
    info = schedule.push(model, push_set, first, device="cpu", dead=[])
    schedule.last_layer(model, push_set, first, device="cpu", epoch=cfg.train.epochs)
    print(row(args.first, model, unseen, info["duplicate_sources"]), flush=True)
    keep, _ = kept_prototypes(model, push_set, args.keep)
    small = pruned(copy.deepcopy(model), keep, args.keep)
    then = variant_config(replace(cfg, model=small.cfg), "alive+" + args.then)
    schedule.last_layer(small, push_set, then, device="cpu", epoch=cfg.train.epochs + 1)
    print(row(f"kept {args.keep} per class, then {args.then}", small, unseen, None), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
