"""Algorithms by name: ``fusiondrive train NAME`` and ``fusiondrive algos`` read this.

An entry is a class plus config overrides, so an ablation (``fusion-no-cbl``) is the same code
as its parent with one switch flipped, registered under its own name. The registry is the only
place an algorithm is named: the decorator right above the class gives the class its own name
(``family``, also the stem of its preset file); decorators stacked above it add variants.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any

from fusiondrive.algos.base import Algorithm, sampler_kind
from fusiondrive.errors import UserError

# Modules that register algorithms when imported; listed here so the registry is complete
# without importing every module at package import time.
ALGORITHM_MODULES = (
    "fusiondrive.algos.fusion",
    "fusiondrive.algos.dt",
    "fusiondrive.algos.bc_safe",
    "fusiondrive.algos.bcq_lag",
    "fusiondrive.algos.bear_lag",
    "fusiondrive.algos.cpq",
    "fusiondrive.algos.icil",
    "fusiondrive.algos.bnn",
    "fusiondrive.algos.gsa",
    "fusiondrive.algos.cdt",
    "fusiondrive.algos.fisor",
)


@dataclass(frozen=True)
class AlgoEntry:
    name: str
    cls: type[Algorithm]
    description: str
    overrides: dict[str, Any] = field(default_factory=dict)  # applied on top of the preset
    family: str = ""  # the class's own name (its first registration); a variant's parent

    @property
    def sampler_kind(self) -> str:
        """``"sequence"`` or ``"transition"``, from the config type (``base.sampler_kind``)."""
        return sampler_kind(self.cls.config_cls)


_REGISTRY: dict[str, AlgoEntry] = {}


def register(name: str, *, description: str | None = None, overrides: dict[str, Any] | None = None):
    """Class decorator: ``@register("bc-safe")``; stack it to add variants with ``overrides``."""

    def wrap(cls: type[Algorithm]) -> type[Algorithm]:
        if name in _REGISTRY and _REGISTRY[name].cls is not cls:
            raise ValueError(f"algorithm name {name!r} registered twice")
        family = next((e.family for e in _REGISTRY.values() if e.cls is cls), name)
        _REGISTRY[name] = AlgoEntry(name, cls, description or cls.description, dict(overrides or {}), family)
        return cls

    return wrap


def _load_all() -> None:
    # Every listed module must import: a typo or a removed file is an error, never a silently
    # missing algorithm.
    for module in ALGORITHM_MODULES:
        importlib.import_module(module)


def get_algorithm(name: str) -> AlgoEntry:
    _load_all()
    if name not in _REGISTRY:
        known = ", ".join(sorted(_REGISTRY))
        raise UserError(f"unknown algorithm {name!r}; known: {known} (see `fusiondrive algos`)")
    return _REGISTRY[name]


def list_algorithms() -> dict[str, AlgoEntry]:
    _load_all()
    return dict(sorted(_REGISTRY.items()))
