"""Tabulate the single-seed runs that chose the prototype recipe, on their selection holdouts.

    python studies/recipe_search.py runs/hi/s1 'runs/hi/F::a note' ... > docs/recipe-search.md

A `RUN::NOTE` argument adds a note on code that changed between runs (the config cannot show it).

Every run is `xpoint train --preset cpu-small` on the first 400 synthetic training shapes for 8
epochs, seed 0 unless the seed column says otherwise (its exact command is read from its
best.pt). The recipe (xpoint's defaults: checkpoint format 2, and the distinct push since
format 3) was chosen by these numbers, which are on each run's selection holdout (40 of those
400 shapes, carved from the training split; the holdout depends on the seed): none of them is
on val. A run is described by how its config differs from the recipe's.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

SAME_FOR_ALL = {"data.max_train_shapes", "train.epochs", "train.val_every", "seed"}


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _recipe() -> dict[str, Any]:
    from xpoint.config import resolve_config, to_dict

    cfg = resolve_config(preset="cpu-small")
    return _flat(to_dict(cfg))


def _row(run: Path, recipe: dict[str, Any], note: str) -> list[str]:
    from xpoint.checkpoint import V1_CONFIG_DEFAULTS, V2_CONFIG_DEFAULTS, load_checkpoint
    from xpoint.config import load_yaml

    # keys added after a run was made: the value it ran with (the version-1 one, the version-2
    # one, or for keys added with the old behaviour as default, that default)
    cfg = {
        **_flat(V1_CONFIG_DEFAULTS),
        **_flat(V2_CONFIG_DEFAULTS),
        "model.add_on_centre": False,
        "model.sigma_init": 0.5,
        "loss.separation_form": "paper",
        "train.init_add_on": "keep",
    }
    cfg.update(_flat(load_yaml(run / "config.yaml")))
    diff = [
        f"{k}={cfg[k]}"
        for k in sorted(cfg)
        if k not in SAME_FOR_ALL and k in recipe and cfg[k] != recipe[k]
    ]
    last = json.loads((run / "metrics.jsonl").read_text().strip().splitlines()[-1])
    before, after = last.get("before_push", {}).get("selection", {}), last.get("selection", {})
    health = last.get("health", {})
    command = load_checkpoint(run / "best.pt").get("provenance", {}).get("command", "")

    def m(s: dict[str, Any]) -> str:
        return " / ".join(f"{100 * s[k]:.1f}" for k in ("mIoU", "mAP", "mAUC")) if s else "-"

    score = (after["mIoU"] + after["mAP"]) / 2 if after else float("nan")
    label = run.name if run.name != "run" else f"{run.parent.parent.name}/{run.parent.name}"
    return [
        label,
        ", ".join(diff) or "(the recipe)",
        m(before),
        m(after),
        f"{100 * score:.1f}",
        f"{health.get('dead', '-')} / {health.get('duplicate_clusters', '-')}",
        f"{health['purity']:.2f}" if health.get("purity") is not None else "-",
        str(cfg.get("seed", "-")),
        note,
        f"`{command}`",
    ]


def main(argv: list[str]) -> int:
    runs = [Path(a.split("::", 1)[0]) for a in argv]
    notes = [a.split("::", 1)[1] if "::" in a else "" for a in argv]
    recipe = _recipe()
    print("# How the prototype recipe was chosen (selection holdouts)\n")
    print(__doc__.split("\n\n", 1)[1].strip() + "\n")
    print(
        "Made with `python studies/recipe_search.py "
        + " ".join(f"'{a}'" if "::" in a else a for a in argv)
        + "`.\n\nColumns: holdout mIoU / mAP / mAUC (%) of the model before the final push and "
        "of best.pt (pushed, after the last-layer phase); the selection score (mean of best.pt's "
        "mIoU and mAP, what `xpoint train` selects by); dead prototypes / duplicate clusters of "
        "best.pt on the holdout and its purity estimate (`xpoint.health`); the seed; a note on "
        "code that changed between runs.\n"
    )
    header = [
        "run",
        "differs from the recipe",
        "before push",
        "best.pt",
        "score",
        "dead / dup",
        "purity",
        "seed",
        "note",
        "command",
    ]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for run, note in zip(runs, notes, strict=True):
        print("| " + " | ".join(_row(run, recipe, note)) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
