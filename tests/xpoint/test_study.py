"""The study runner on a tiny grid: cells, resume, tables with mean +- std over seeds."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from xpoint.errors import UsageError
from xpoint.study import StudyHooks, aggregate, load_cells, load_study, run_study, write_tables

TINY = """\
data: {data}
make_data: {{train: 16, val: 4, seed: 0, points: 128, categories: [Bag, Bottle, Chair, Mug]}}
set:
  model.backbone: tiny
  model.feature_dim: 16
  model.prototypes_per_class: 1
  data.num_points: 64
  train.epochs: 1
  train.batch_size: 4
  train.eval_batch_size: 8
  train.self_check: 0
  train.last_layer_epochs: 1
seeds: [0, 1]
threads: 1
audit: {{shapes: 2}}
variants:
  proto: {{}}
  baseline: {{set: {{model.prototypes: false}}}}
  proto-pa2: {{set: {{model.prototypes_per_class: 2}}, seeds: [0]}}
tables:
  headline: [baseline, proto]
  pa: [proto, proto-pa2]
"""


def _spec(tmp_path: Path):
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY.format(data=tmp_path / "data"))
    return load_study(path)


def test_cells_run_headline_first(tmp_path: Path) -> None:
    spec = _spec(tmp_path)
    order = [(v.name, s) for v, s in spec.cells()]
    assert order == [
        ("proto", 0),
        ("baseline", 0),
        ("proto", 1),
        ("baseline", 1),
        ("proto-pa2", 0),
    ]


def test_bad_study_files_are_refused(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("variants: {a: {}}\ntables: {headline: [a, b]}\n")
    with pytest.raises(UsageError, match="unknown variant"):
        load_study(bad)
    bad.write_text("variants: {a: {sett: {}}}\n")
    with pytest.raises(UsageError, match="only `set`, `seeds` and `preset`"):
        load_study(bad)


@pytest.mark.slow
def test_a_tiny_grid_runs_resumes_and_tabulates(tmp_path: Path) -> None:
    spec = _spec(tmp_path)
    audits = []

    def audit(best: Path, val: Path, shapes: int, stability: bool) -> dict:
        audits.append(best)
        return {
            "counts": {
                "dead": 1,
                "duplicate_clusters": 0,
                "consistent": 1,
                "consistency_defined": 2,
            },
            "means": {"purity": 0.5},
            "data": {"shapes": shapes},
        }

    out = tmp_path / "study"
    done = run_study(spec, out, StudyHooks(audit=audit))
    assert done == [
        "proto/seed0",
        "baseline/seed0",
        "proto/seed1",
        "baseline/seed1",
        "proto-pa2/seed0",
    ]
    assert len(audits) == 3  # prototype cells only
    cell = json.loads((out / "cells" / "proto" / "seed0" / "cell.json").read_text())
    assert cell["val"]["points_evaluated"] == "annotated" and "mIoU_19" in cell["val"]
    assert cell["unprojected"]["mIoU"] is not None  # the same run before its final push
    assert cell["selection_split"] == "selection"
    # resumable per cell: a finished grid runs nothing; a removed cell runs again alone
    assert run_study(spec, out, StudyHooks(audit=audit)) == []
    (out / "cells" / "baseline" / "seed1" / "cell.json").unlink()
    assert run_study(spec, out, StudyHooks(audit=audit)) == ["baseline/seed1"]
    result = write_tables(spec, out, command="xpoint study tiny.yaml --out study")
    agg = result["variants"]
    values = agg["proto"]["mIoU"]["values"]
    assert agg["proto"]["mIoU"]["n"] == 2 and len(values) == 2
    mean = sum(values) / 2
    assert agg["proto"]["mIoU"]["mean"] == pytest.approx(mean)
    assert agg["proto"]["mIoU"]["std"] == pytest.approx(abs(values[0] - values[1]) / 2**0.5)
    md = (out / "study.md").read_text()
    assert "Per class (Table 2 layout)" in md and "Prototypes per class" in md
    assert "| Grasp |" in md and "**Average** (19 rows)" in md and "xpoint study tiny.yaml" in md
    assert "Prototype audit" in md
    assert (
        aggregate(load_cells(spec, out)) == json.loads((out / "study.json").read_text())["variants"]
    )


@pytest.mark.parametrize(
    "name", ["cpu-small.yaml", "cpu-small-levers.yaml", "cpu-small-head-levers.yaml", "paper.yaml"]
)
def test_the_shipped_studies_resolve(name: str) -> None:
    from xpoint.study import cell_config

    spec = load_study(Path(__file__).resolve().parents[2] / "studies" / name)
    for variant, seed in spec.cells():
        cfg = cell_config(spec, variant, seed)
        assert cfg.seed == seed
    names = {v.name for v in spec.variants}
    assert "proto" in names  # the recipe, against which every lever is read
    if "levers" not in name:  # the levers are read against the recipe alone
        assert "baseline" in names
    assert len(spec.seeds) >= 3


def test_a_variant_may_bring_its_own_preset(tmp_path: Path) -> None:
    from xpoint.study import cell_config, train_command

    spec_file = tmp_path / "b.yaml"
    spec_file.write_text(
        "preset: cpu-small\nset: {train.epochs: 2}\nvariants:\n  pn2: {}\n"
        "  ptv3: {preset: ptv3-cpu-small, set: {model.prototypes: false}}\n"
        "tables: {backbones: [pn2, ptv3]}\n"
    )
    spec = load_study(spec_file)
    pn2, ptv3 = spec.variants
    assert cell_config(spec, pn2, 0).model.backbone == "pointnet2_ssg"
    cfg = cell_config(spec, ptv3, 0)
    assert (cfg.model.backbone, cfg.model.prototypes, cfg.train.epochs) == ("ptv3", False, 2)
    assert cfg.model.ptv3.enc_channels == [16, 32, 64, 128]  # the ptv3-cpu-small layout
    assert "--preset ptv3-cpu-small" in train_command(spec, ptv3, 0, tmp_path / "run")
    spec_file.write_text("variants: {a: {preset: nope}}\n")
    with pytest.raises(UsageError, match="nope"):
        load_study(spec_file)


def test_parallel_workers_start_after_the_data_exists(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """--jobs N: the parent generates missing data once; N workers that each did raced on it."""
    import xpoint.cli.study as cli_study
    from xpoint.cli import main

    path = tmp_path / "tiny.yaml"
    path.write_text(TINY.format(data=tmp_path / "data"))
    seen: list[bool] = []

    class Worker:
        def wait(self) -> int:
            return 3  # no cells run, so the runner stops before its tables

    real_popen = cli_study.subprocess.Popen

    def popen(argv: list[str], **kwargs: object) -> object:
        if "--worker" not in argv:  # anything else (git for provenance) runs for real
            return real_popen(argv, **kwargs)  # type: ignore[call-overload]
        seen.append((tmp_path / "data" / "train.h5").is_file())
        seen.append((tmp_path / "data" / "val.h5").is_file())
        return Worker()

    monkeypatch.setattr(cli_study.subprocess, "Popen", popen)
    code = main(["study", str(path), "--out", str(tmp_path / "study"), "--jobs", "2"])
    assert code == 1 and seen == [True] * 4
