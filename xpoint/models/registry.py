"""The backbone registry: a name -> factory dict filled by a decorator.

Each factory takes the `ModelConfig` and returns an `nn.Module` whose `forward(xyz (B, N, 3))`
returns per-point features (B, N, D) with `D = cfg.feature_dim`, and whose attribute
`out_dim == D`. The CLI reads its `--backbone` choices from `available_backbones()`.

Registered here (by importing their modules): ``pointnet2_msg``, ``pointnet2_ssg``
(`xpoint.models.pointnet2`), ``dgcnn`` (`xpoint.models.dgcnn`), ``ptv3``
(`xpoint.models.ptv3`, PointTransformerV3) and ``tiny`` (`xpoint.models.tiny`, for tests).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import TYPE_CHECKING, TypeVar

from xpoint.errors import UsageError

if TYPE_CHECKING:
    from torch import nn

    from xpoint.config import ModelConfig

BackboneFactory = Callable[["ModelConfig"], "nn.Module"]
F = TypeVar("F", bound=BackboneFactory)

BACKBONES: dict[str, BackboneFactory] = {}
"""Backbone name -> factory `(ModelConfig) -> nn.Module`."""

_BACKBONE_MODULES = ("xpoint.models.pointnet2", "xpoint.models.dgcnn", "xpoint.models.ptv3")
_OPTIONAL_MODULES = ("xpoint.models.tiny",)


def register_backbone(name: str) -> Callable[[F], F]:
    """Decorator: register `factory(cfg) -> nn.Module` under `name` (names are unique)."""

    def decorator(factory: F) -> F:
        existing = BACKBONES.get(name)
        if existing is not None and existing is not factory:
            same_origin = (getattr(existing, "__module__", None), existing.__qualname__) == (
                getattr(factory, "__module__", None),
                factory.__qualname__,
            )
            if not same_origin:  # a module re-imported under its own name may re-register
                raise ValueError(
                    f"backbone {name!r} is already registered by "
                    f"{existing.__module__}.{existing.__qualname__}"
                )
        BACKBONES[name] = factory
        return factory

    return decorator


def _load_backbone_modules() -> None:
    """Import the modules that register backbones (the optional ones only if they exist)."""
    for module in _BACKBONE_MODULES:
        importlib.import_module(module)
    for module in _OPTIONAL_MODULES:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:  # the module exists but one of its imports is missing
                raise


def available_backbones() -> list[str]:
    """The registered backbone names, sorted."""
    _load_backbone_modules()
    return sorted(BACKBONES)


def create_backbone(cfg: ModelConfig) -> nn.Module:
    """Build the backbone `cfg.backbone` names (features (B, N, cfg.feature_dim)).

    Raises:
        UsageError: the name is not registered; the message lists the choices.
    """
    _load_backbone_modules()
    factory = BACKBONES.get(cfg.backbone)
    if factory is None:
        raise UsageError(
            f"unknown backbone {cfg.backbone!r}; choose one of {', '.join(sorted(BACKBONES))}"
        )
    return factory(cfg)
