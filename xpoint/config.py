"""Configuration: frozen dataclasses are the single source of truth.

Precedence: dataclass defaults < `--preset NAME` < `--config FILE.yaml` < `--set a.b=value`
(< the dedicated CLI flags such as `--epochs`, which are `--set` shortcuts). Unknown keys are
rejected with a message naming them. The resolved config is stored in every checkpoint and
written beside every run as `config.yaml`.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any, Literal

from xpoint.errors import UsageError

Task = Literal["multiclass", "multilabel"]


@dataclass(frozen=True)
class PTv3Config:
    """PointTransformerV3's layout (`xpoint.models.ptv3`); read only when backbone is ptv3.

    The defaults are PTv3 as Pointcept defines it (the paper's size): five encoder stages,
    four decoder stages, patches of 1024 voxels, a 0.02 grid on the unit-sphere shape.
    """

    grid_size: float = 0.02
    """Voxel edge of the grid sampling, in the normalised (unit-sphere) shape's units."""
    orders: list[str] = field(default_factory=lambda: ["z", "z-trans", "hilbert", "hilbert-trans"])
    shuffle_orders: bool = True
    """Shuffle the orders across blocks at every resolution (training only)."""
    enc_depths: list[int] = field(default_factory=lambda: [2, 2, 2, 6, 2])
    enc_channels: list[int] = field(default_factory=lambda: [32, 64, 128, 256, 512])
    enc_heads: list[int] = field(default_factory=lambda: [2, 4, 8, 16, 32])
    enc_patch_size: int = 1024
    dec_depths: list[int] = field(default_factory=lambda: [2, 2, 2, 2])
    dec_channels: list[int] = field(default_factory=lambda: [64, 64, 128, 256])
    dec_heads: list[int] = field(default_factory=lambda: [4, 4, 8, 16])
    dec_patch_size: int = 1024
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    drop_path: float = 0.3
    attn_drop: float = 0.0
    embed_kernel: int = 5
    """Kernel of the embedding's submanifold convolution (Pointcept: 5)."""


@dataclass(frozen=True)
class ModelConfig:
    """What to build. `prototypes=False` is the baseline (same backbone, plain head)."""

    backbone: str = "pointnet2_msg"
    """A name in `xpoint.models.BACKBONES` (pointnet2_msg, pointnet2_ssg, dgcnn, ...)."""
    feature_dim: int = 128
    """D: per-point feature size the backbone emits."""
    width: float = 1.0
    """Multiplier on the backbone's hidden channel counts (1.0 = the benchmark's layout)."""
    knn: int = 20
    """k of DGCNN's dynamic graph (the benchmark uses 40)."""
    task: Task = "multiclass"
    """multiclass: 19-way softmax with No Label (the paper); multilabel: 18 sigmoids (CSC)."""
    prototypes: bool = True
    prototypes_per_class: int = 3
    """P_a. In shared mode the layer has P_a * 18 prototypes, not tied to a class."""
    shared_prototypes: bool | None = None
    """None: shared in multilabel, class-specific in multiclass."""
    no_label_prototypes: bool = True
    """Multiclass only: give No Label its own P_a prototypes (P = 19 P_a) instead of none."""
    sigma_min: float = 0.05
    """Floor on each prototype's sigma (the density peak grows like 1/sigma)."""
    sigma_init: float = 0.5
    """Every prototype's starting sigma (HyperPG's code: 0.5; with mu = 1 a density then
    falls to 60 % of its peak at cosine 0.5, so smaller values start more local prototypes)."""
    add_on: bool = True
    """Prototype models: a linear layer (D -> D, ProtoPNet's add-on layer) between the backbone
    and the prototypes, so the latent space the anchors live in is not confined to the cone of
    the backbone's ReLU outputs. `ModelOutput.features` are then its outputs."""
    add_on_centre: bool = False
    """A BatchNorm before the add-on's linear map (`xpoint.models.xpointnet.AddOn`)."""
    add_on_hidden: int = 0
    """0: the add-on is its linear map. H > 0: a residual block after it, y + W2 relu(W1 y)
    with W1 (H x D) and W2 (D x H), W2 started at zero, so the add-on starts as the linear map
    and can bend the latent space where a linear map cannot (`xpoint.models.xpointnet.AddOn`)."""
    learn_mu: bool = False
    """True: every prototype learns its mean cosine mu (HyperPG; the density may peak on a shell
    around the anchor). False: mu stays at 1, the density peaks at the anchor itself, so the
    cluster loss pulls a class's points onto its anchors and the push moves them little."""
    head_init: float = 8.0
    """Scale of the prototype head's initial weights: +head_init to a prototype's own class,
    -head_init/2 to the others (ProtoPNet's +1/-0.5 at 1.0). Densities are O(1), so at 1.0 the
    initial logits span about one unit and the softmax starts near uniform."""
    truncated: bool = True
    """True: truncated-Gaussian density on [-1, 1] (the paper); False: the untruncated log-kernel
    of the public HyperPG code, for comparison."""
    ptv3: PTv3Config = field(default_factory=PTv3Config)
    """The ptv3 backbone's layout (ignored by the other backbones)."""

    def uses_shared_prototypes(self) -> bool:
        if self.shared_prototypes is None:
            return self.task == "multilabel"
        return self.shared_prototypes


@dataclass(frozen=True)
class DataConfig:
    num_points: int = 2048
    """N: points per shape fed to the model (shapes are resampled with FPS when they differ)."""
    workers: int = 0
    max_train_shapes: int | None = None
    """Use only the first shapes of the training split (sanity checks)."""
    max_val_shapes: int | None = None
    """Validate on only the first shapes of the validation split (sanity checks)."""
    val_fraction: float = 0.1
    """When `xpoint train --data` is one .h5 file: the share of each category held out for
    validation (seeded by `seed`; see `xpoint.train.holdout_split`)."""
    select_fraction: float = 0.1
    """The share of each category of the *training* split held out for selection (best epoch,
    prototype health), seeded by `seed`; the model never trains on it. Validation is then
    for reporting only. 0: select on validation (the benchmark's habit, which lets the reported
    number choose the model)."""


@dataclass(frozen=True)
class AugmentConfig:
    """The paper's augmentations, applied to training shapes only, seeded per (epoch, shape)."""

    jitter: float = 0.05
    """RandomJitter: uniform noise in [-jitter, jitter] per coordinate; 0 disables."""
    shuffle: bool = True
    """RandomShuffle of point order (labels move with their points)."""
    rotation: Literal["none", "up", "so3"] = "up"
    """RandomRotation about the up (y) axis, uniform over SO(3), or none."""


@dataclass(frozen=True)
class LossConfig:
    """Weights of the loss terms; the paper's total is their unweighted sum."""

    ce: float = 1.0
    dice: float = 1.0
    cluster: float = 1.0
    separation: float = 1.0
    dice_form: Literal["auto", "benchmark", "stable"] = "auto"
    """The Dice term's form (`xpoint.losses.stable_dice_terms`): `auto` = stable for the
    multi-class head (the benchmark's form collapses rare classes under the softmax) and the
    benchmark's exact form for multi-label (what reproducing the benchmark needs). `loss.dice`
    stays the weight."""
    cluster_form: Literal["paper", "per_prototype", "per_point"] = "per_point"
    """`paper`: the paper's cluster loss (max over a class's points and prototypes, so only the
    best prototype of a class is pulled); `per_prototype`: every prototype is pulled towards its
    best point of its class (`xpoint.losses.per_prototype_cluster_loss`); `per_point`:
    ProtoPNet's form, every point towards its best own prototype
    (`xpoint.losses.per_point_cluster_loss`)."""
    separation_form: Literal["paper", "per_point"] = "paper"
    """`paper`: the paper's separation loss (max over a class's points and the other classes'
    prototypes); `per_point`: every point away from its most active other-class prototype
    (`xpoint.losses.per_point_separation_loss`)."""
    diversity: float = 0.0
    """Weight of `xpoint.losses.diversity_loss` between same-class anchors (0: off)."""
    purity: float = 0.0
    """Weight of `xpoint.losses.support_purity_loss` on the model's cosines during training
    (multi-class, class-specific prototypes; 0: off)."""
    last_layer_l1: float = 1e-4
    """Weight of the L1 on off-class head weights in the last-layer phase (ProtoPNet's 1e-4)."""


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 25
    batch_size: int = 96
    eval_batch_size: int = 16
    optimizer: Literal["adamw", "adam", "sgd"] = "adamw"
    lr: float = 1e-3
    weight_decay: float = 1e-8
    grad_clip: float | None = None
    scheduler: Literal["none", "cosine"] = "none"
    """Learning-rate schedule, stepped once per epoch: constant (the paper) or cosine decay
    to `min_lr` over `epochs`."""
    min_lr: float = 0.0
    select_metric: Literal["mIoU+mAP", "mAP", "mIoU"] = "mIoU+mAP"
    """What picks best.pt on the selection holdout: the mean of mIoU and mAP (default; mAP alone
    cannot see a class whose probability never reaches the aIoU thresholds), or one of them."""
    val_every: int = 1
    """Evaluate on val (for the log only) every this many epochs; 0: only best.pt, at the end."""
    warmup_epochs: int = 0
    """Prototype models: the first epochs train backbone and prototypes with the head frozen at
    its initialisation (+1 own class / -0.5 others), as ProtoPNet's warm-up."""
    push_epochs: list[int] = field(default_factory=list)
    """Prototype models: after these epochs, push (project every prototype onto training points,
    `xpoint.models.push`) and run the last-layer phase."""
    push_at_end: bool = True
    """Prototype models: push after the last epoch too, so best.pt is a projected model (best.pt
    is then chosen among the pushed states only)."""
    push_refit: Literal["cap", "match", "owned", "class", "keep"] = "keep"
    """How (mu, sigma) are refitted at a push (`xpoint.models.refit`). `keep` (the recipe's): mu
    stays at 1 (`model.learn_mu` false) and sigma is learnt afterwards in the last-layer phase
    (`last_layer_sigma`) against the task loss, not fitted to a heuristic; docs/recipe-search.md.
    With a learnt mu, `class` (truncated-normal fit to the cosines of the class's training
    points) beat `cap` on the cpu-small selection holdouts (docs/push-refit-cpu-small.md)."""
    last_layer_epochs: int = 10
    """Epochs of the last-layer phase after each push: the head (and sigma with
    `last_layer_sigma`) on CE + Dice + L1 `loss.last_layer_l1` on off-class weights; backbone
    and anchors frozen, so the model stays projected."""
    last_layer_lr: float = 1e-2
    """Adam learning rate of the last-layer phase."""
    push_select: Literal["nearest", "distinct", "pure", "alive"] = "alive"
    """Which training points a push puts the anchors on: `nearest`, each anchor's max-cosine
    candidate (checkpoint format <= 2); `distinct` (the default of format 3), the same, then
    a class's duplicates (anchors within cosine 0.95 of a kept one, or on its point) are moved
    onto distinct training points of the class that its other anchors leave uncovered
    (`xpoint.models.class_kmeans`); `pure` (the default of format 4), every class's anchors
    onto distinct training points of the class whose nearest points in other training shapes
    most often carry the class: the audit's purity, scored on a sample of whole training shapes
    (`xpoint.models.pure_anchors`); `alive` (the default since format 5), the pure push, then
    every prototype that would be dead on that sample (the most active of all prototypes on
    under 1 % of its class's points) moved onto a distinct point of its class that it wins
    (`xpoint.models.alive_anchors`). On three cpu-small runs (seeds 0-2; each unprojected model
    pushed every way), on 400 training shapes they never saw, alive against pure: dead
    prototypes 2 / 3 / 1 against 8 / 5 / 5, mAP +1.8 / +0.9 / +0.6, purity -0.003 / -0.004 /
    -0.014 (docs/recipe-search.md, its last section)."""
    init_add_on: Literal["keep", "standardise"] = "keep"
    """Prototype models with `train.init_anchors: data` and an add-on layer without BatchNorm:
    `standardise` rescales and shifts the add-on's linear map once, before the anchors are
    chosen, so that it sees per-channel standardised backbone features (their statistics over
    the first training shapes): the add-on's outputs, and so the anchors started on them, are
    then spread over the sphere instead of nearly parallel. Trained freely afterwards."""
    init_anchors: Literal["random", "data"] = "data"
    """Prototype models: `random` keeps the layer's initialisation (Kaiming-normal anchors);
    `data` puts every anchor on a training point of its class before the first epoch
    (`xpoint.prototype_schedule.init_anchors_from_data`)."""
    last_layer_sigma: bool = False
    """Train each prototype's sigma with the head in the last-layer phase (anchors stay on their
    training points, so the model stays projected). Off: in the cpu-small study the head-only
    last layer scored higher on the selection holdout (docs/study-cpu-small.md, ablations)."""
    last_layer_add_on: bool = False
    """Train the add-on layer in the last-layer phase too, with every pushed anchor tied to its
    source training point: the anchor is the add-on's output at that point's (frozen) backbone
    feature, recomputed at every step, so the model stays exactly projected while the latent
    space adapts to the anchors the push chose (`xpoint.prototype_schedule.last_layer`). Keeps
    the backbone features of the push set in memory (shapes x points x D floats)."""
    last_layer_add_on_lr: float | None = None
    """Adam learning rate of the add-on in that phase (None: `last_layer_lr`)."""
    last_layer_cluster: float = 0.0
    """Weight of the cluster term (`loss.cluster_form`) in the last-layer phase; see
    `last_layer_separation`."""
    last_layer_separation: float = 0.0
    """Weights of the cluster and separation terms (`loss.cluster_form`, `loss.separation_form`)
    in the last-layer phase when the activations can change there (the tied add-on or
    `last_layer_sigma`); 0: the phase trains on CE + Dice (+ L1) only."""
    last_layer_purity: float = 0.0
    """With the tied add-on: weight of `xpoint.losses.support_purity_loss` (1 - a soft purity
    of every prototype's most activated points) inside the tie's penalty, which the phase adds
    times `xpoint.prototype_schedule.TIE_SPREAD` (100): the loss gains 100 x (spread + this x
    (1 - soft purity)); 0: off."""
    last_layer_consistency: float = 0.0
    """With the tied add-on: weight of `xpoint.losses.support_consistency_loss` (1 - a soft
    consistency: every shape in which a prototype's class is present counts alike) inside the
    tie's penalty, beside `last_layer_purity`; 0: off."""
    last_layer_distill: float = 0.0
    """With the tied add-on: weight of a self-distillation term, the KL divergence of the
    phase's predictions from the model's own just before the push, per point (multi-label: the
    binary cross-entropy to those probabilities; `xpoint.prototype_schedule.self_distillation`),
    so that the add-on can make the prototypes pure without moving the class scores' ranking
    far from the joint-trained model's; 0: off."""
    tied_epochs: int = 0
    """Epochs of the tied joint phase after each push's last-layer phase (which then runs once
    more): every parameter but the anchors trains on the augmented training shapes while every
    pushed anchor is its source training point's feature, recomputed through the whole network
    at each step, so the model stays projected (`xpoint.tied_joint`); 0: off."""
    tied_lr: float = 2e-4
    """AdamW learning rate of the tied joint phase."""
    tied_purity: float = 0.0
    """Weight of `xpoint.losses.support_purity_loss` in the tied joint phase (times
    `xpoint.prototype_schedule.TIE_SPREAD`, as `last_layer_purity`); 0: off."""
    head_epochs: int = 0
    """Epochs of the head alone after each push's last-layer phase (and the tied joint phase's):
    CE + Dice + L1 `loss.last_layer_l1` on the push set's densities at `last_layer_lr`, with
    the add-on, anchors, mu and sigma fixed, so the prototypes' activations, and with them
    their purity, consistency and health, do not move (`prototype_schedule.head_only`); 0: off."""
    reseed_dead: bool = False
    """At a push, move prototypes that are dead on the selection holdout (see
    `xpoint.health`) onto the training points of their class their class's prototypes cover
    worst, instead of their max-cosine point."""
    self_check: int = 20
    """Shapes of the self-check split: when the training data comes from the synthetic
    generator, `best.pt` records its metrics on this many freshly generated shapes (seed and
    generator recorded), so anyone can verify the checkpoint's numbers. 0 disables."""


@dataclass(frozen=True)
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    seed: int = 0


def _cpu_schedule(**train: Any) -> dict[str, Any]:
    """The data, schedule and augmentation of the presets that train on a CPU (a fresh dict):
    512 points, 16 epochs of batch 16 at lr 2e-3 with cosine decay, jitter 0.01; `train`
    adds train settings."""
    return {
        "data": {"num_points": 512},
        "train": {
            "epochs": 16,
            "batch_size": 16,
            "lr": 2e-3,
            "eval_batch_size": 32,
            "scheduler": "cosine",
            **train,
        },
        "augment": {"jitter": 0.01},
    }


PRESETS: dict[str, dict[str, Any]] = {
    # The paper's settings (section 4): AdamW 1e-3, wd 1e-8, 25 epochs, batch 96, D 128, P_a 3.
    "paper": {},
    # What trains to a useful model on the synthetic benchmark in minutes on two CPU cores:
    # PointNet++ SSG at half width, D 64, 512 points, 16 epochs with cosine decay. Prototype
    # models train on CE + Dice (the paper's cluster and separation terms at weight 0) and end
    # with the alive push and a last layer with the add-on tied to the anchors' points and the
    # soft support purity at weight 1: on training shapes three 8-epoch runs never saw (seeds
    # 0-2, docs/recipe-search.md) mIoU / mAP / mAUC 36.6 / 61.5 / 83.2, purity 0.69, 24 of 54
    # prototypes consistent, against 27.1 / 58.1 / 80.6, 0.61, 13 for the paper's terms with a
    # head-only last layer (baseline 25.9 / 62.6 / 83.0). Then (xpoint 0.4.7) 20 epochs of the
    # head alone on the final activations (`train.head_epochs`): the same prototypes, mAP +1.3
    # and mAUC +0.9 on those shapes, holdout selection 55.9 against 55.6 at the study's budget
    # (docs/study-cpu-small-levers.md, `proto-head`). On the synthetic benchmark (800 train /
    # 200 val shapes) one epoch takes ~10-20 s on one core.
    "cpu-small": {
        "model": {"backbone": "pointnet2_ssg", "width": 0.5, "feature_dim": 64},
        **_cpu_schedule(last_layer_add_on=True, last_layer_purity=1.0, head_epochs=20),
        "loss": {"cluster": 0.0, "separation": 0.0},
    },
    # PointTransformerV3 at the size Pointcept defines it, with the paper's training settings.
    "ptv3": {"model": {"backbone": "ptv3"}},
    # A PTv3 that trains on a CPU: cpu-small's schedule, four thin stages, 0.05 grid, 128-voxel
    # patches (speed: bench/README.md, "Mixed precision and PointTransformerV3").
    "ptv3-cpu-small": {
        "model": {
            "backbone": "ptv3",
            "feature_dim": 64,
            "ptv3": {
                "grid_size": 0.05,
                "enc_depths": [1, 1, 1, 1],
                "enc_channels": [16, 32, 64, 128],
                "enc_heads": [1, 2, 4, 8],
                "enc_patch_size": 128,
                "dec_depths": [1, 1, 1],
                "dec_channels": [32, 32, 64],
                "dec_heads": [2, 2, 4],
                "dec_patch_size": 128,
                "drop_path": 0.1,
                "embed_kernel": 3,
            },
        },
        **_cpu_schedule(),
    },
}


def to_dict(cfg: Any) -> dict[str, Any]:
    """A plain nested dict of primitives (what checkpoints and YAML hold)."""
    return dataclasses.asdict(cfg)


def from_dict(data: dict[str, Any], cls: type = Config, where: str = "config") -> Any:
    """Build `cls` from a nested dict, rejecting unknown keys and checking types."""
    if not isinstance(data, dict):
        raise UsageError(f"{where}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise UsageError(
            f"{where}: unknown key(s) {', '.join(unknown)}; expected {', '.join(sorted(known))}"
        )
    values = {}
    for name, value in data.items():
        tp = hints[name]
        if isinstance(tp, type) and is_dataclass(tp):
            values[name] = from_dict(value, tp, f"{where}.{name}")
        else:
            values[name] = _coerce(value, tp, f"{where}.{name}")
    return cls(**values)


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is Literal:
        if value not in args:
            raise UsageError(f"{where}: {value!r} is not one of {', '.join(map(repr, args))}")
        return value
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except UsageError as exc:
                errors.append(str(exc))
        raise UsageError(errors[0] if errors else f"{where}: bad value {value!r}")
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise UsageError(f"{where}: expected true/false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise UsageError(f"{where}: expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise UsageError(f"{where}: expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise UsageError(f"{where}: expected a string, got {value!r}")
    if origin is list:
        if not isinstance(value, (list, tuple)):
            raise UsageError(f"{where}: expected a list, got {value!r}")
        return (
            [_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value)]
            if args
            else list(value)
        )
    return value


def deep_merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    """`base` updated by `update`, recursively for nested mappings (neither is modified)."""
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def parse_override(text: str) -> dict[str, Any]:
    """`a.b=value` -> {"a": {"b": value}}, the value parsed as YAML (so 3, 1e-3, true, null)."""
    import yaml

    from xpoint.safe_yaml import load as safe_load  # bounded: no aliases, no deep nesting

    if "=" not in text:
        raise UsageError(f"--set {text!r}: expected KEY=VALUE, e.g. train.epochs=5")
    key, raw = text.split("=", 1)
    try:
        value = safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise UsageError(f"--set {text!r}: empty key")
    out: dict[str, Any] = {parts[-1]: value}
    for part in reversed(parts[:-1]):
        out = {part: out}
    return out


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML config file with the bounded safe loader (`xpoint.safe_yaml.load_file`)."""
    from xpoint.safe_yaml import load_file

    path = Path(path)
    data = load_file(path) or {}
    if not isinstance(data, dict):
        raise UsageError(f"{path}: expected a mapping at the top level")
    return data


def resolve_config(
    preset: str | None = None,
    config_file: str | Path | None = None,
    overrides: list[str] | tuple[str, ...] = (),
) -> Config:
    """Defaults < preset < config file < `--set` overrides, validated."""
    data = to_dict(Config())
    if preset is not None:
        if preset not in PRESETS:
            raise UsageError(f"--preset {preset!r}: unknown; choose from {', '.join(PRESETS)}")
        data = deep_merge(data, PRESETS[preset])
    if config_file is not None:
        data = deep_merge(data, load_yaml(config_file))
        try:  # a bad value in the file: name the file
            from_dict(data)
        except UsageError as exc:
            raise UsageError(f"{config_file}: {exc}") from None
    for text in overrides:
        data = deep_merge(data, parse_override(text))
    return from_dict(data)


def dump_yaml(cfg: Config) -> str:
    """The config as YAML text."""
    import yaml

    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


__all__ = [
    "AugmentConfig",
    "Config",
    "DataConfig",
    "LossConfig",
    "ModelConfig",
    "PRESETS",
    "PTv3Config",
    "TrainConfig",
    "deep_merge",
    "dump_yaml",
    "from_dict",
    "load_yaml",
    "parse_override",
    "replace",
    "resolve_config",
    "to_dict",
]
