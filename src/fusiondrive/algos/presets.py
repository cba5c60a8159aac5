"""Training presets: ``configs/train/<name>.yaml`` holds ``quick`` and ``paper`` sections.

A config is built as: the config class's defaults, then the preset section of the algorithm's
YAML file (``<name>.yaml``, falling back to the file of the class's base name so an ablation
shares its parent's presets), then the registry entry's overrides (the ablation switch), then
the caller's overrides. No YAML file means the class defaults are both presets.

A preset file may start with ``inherit: <other>``: it then holds only what differs, each of its
sections laid over the same section of ``<other>.yaml`` (and ``<other>``'s further sections are
its own too). Adding a baseline therefore takes one algorithm file and one preset YAML.
"""

from __future__ import annotations

import dataclasses
from importlib import resources
from typing import Any

import yaml

from fusiondrive.algos.base import AlgoConfig
from fusiondrive.algos.registry import AlgoEntry
from fusiondrive.errors import UserError

# Every algorithm has these two; a preset file may add its own (fusion.yaml adds "cpu").
PRESETS = ("quick", "paper")
INHERIT_KEY = "inherit"


def _preset_file(stem: str, seen: tuple[str, ...] = ()) -> dict[str, dict[str, Any]] | None:
    """``configs/train/<stem>.yaml`` as ``{preset: values}`` with its ``inherit`` resolved, or
    None when the package ships no such file."""
    path = resources.files("fusiondrive") / "configs" / "train" / f"{stem}.yaml"
    if not path.is_file():
        return None
    data = yaml.safe_load(path.read_text()) or {}
    where = f"configs/train/{stem}.yaml"
    if not isinstance(data, dict):
        raise ValueError(f"{where} must map each preset name to a mapping")
    parent_stem = data.pop(INHERIT_KEY, None)
    if not all(isinstance(v, dict | None) for v in data.values()):
        raise ValueError(f"{where} must map each preset name to a mapping")
    sections = {name: dict(values or {}) for name, values in data.items()}
    if parent_stem is None:
        return sections
    if parent_stem in (stem, *seen):
        raise ValueError(f"{where}: inherit: {parent_stem} makes a cycle ({' -> '.join((*seen, stem))})")
    parent = _preset_file(str(parent_stem), (*seen, stem))
    if parent is None:
        raise ValueError(
            f"{where}: inherit: {parent_stem}, but configs/train/{parent_stem}.yaml does not exist"
        )
    return {name: {**parent.get(name, {}), **sections.get(name, {})} for name in {**parent, **sections}}


def _entry_presets(entry: AlgoEntry) -> dict[str, dict[str, Any]] | None:
    for stem in dict.fromkeys((entry.name, entry.family or entry.name)):
        sections = _preset_file(stem)
        if sections is not None:
            return sections
    return None


def preset_names(entry: AlgoEntry) -> tuple[str, ...]:
    """Every preset this entry accepts: quick, paper and any its YAML adds."""
    return tuple(dict.fromkeys([*PRESETS, *(_entry_presets(entry) or {})]))


def preset_values(entry: AlgoEntry, preset: str) -> dict[str, Any]:
    """The ``preset`` section for this entry (empty when no YAML file exists)."""
    sections = _entry_presets(entry)
    known = preset_names(entry)
    if preset not in known:
        which = f" for {entry.name}" if sections is not None else ""
        raise UserError(f"unknown preset {preset!r}{which}; choose one of {', '.join(known)}")
    return dict((sections or {}).get(preset, {}))


def _coerce(field: dataclasses.Field, value: Any) -> Any:
    # JSON and YAML give lists where the dataclass holds tuples (modalities, hidden sizes).
    if isinstance(value, list) and str(field.type).startswith("tuple"):
        value = tuple(value)
    _check_type(field, value)
    return value


_SCALARS = {"int": (int,), "float": (int, float), "bool": (bool,), "str": (str,)}


def _check_type(field: dataclasses.Field, value: Any) -> None:
    """A config value of the wrong kind (``--set context_length=abc``) -> one-line UserError."""
    kind = str(field.type).replace(" ", "")
    optional = kind.endswith("|None") or kind.startswith("None|")
    kind = kind.removesuffix("|None").removeprefix("None|")
    if value is None and optional:
        return
    if kind in _SCALARS:
        ok = isinstance(value, _SCALARS[kind]) and (kind == "bool" or not isinstance(value, bool))
    elif kind.startswith("tuple["):
        inner = kind[len("tuple[") :].split(",")[0]
        ok = (
            isinstance(value, tuple)
            and all(
                isinstance(v, _SCALARS[inner]) and (inner == "bool" or not isinstance(v, bool)) for v in value
            )
            if inner in _SCALARS
            else isinstance(value, tuple)
        )
    else:
        return  # a type this check does not know: the config class validates it
    if not ok:
        raise UserError(f"config value {field.name} must be of type {kind}, got {value!r}")


def config_from_dict(config_cls: type[AlgoConfig], values: dict[str, Any], *, base: AlgoConfig | None = None):
    """``config_cls`` with ``values`` applied (on top of ``base`` if given); unknown keys -> UserError."""
    fields = {f.name: f for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise UserError(
            f"unknown config keys {unknown} for {config_cls.__name__}; known: {', '.join(sorted(fields))}"
        )
    current = dataclasses.asdict(base) if base is not None else {}
    current.update({k: _coerce(fields[k], v) for k, v in values.items()})
    return config_cls(**current)


def build_config(
    entry: AlgoEntry, preset: str = "quick", overrides: dict[str, Any] | None = None, steps: int | None = None
) -> AlgoConfig:
    """Defaults -> preset -> the entry's switch -> caller overrides -> ``steps``."""
    # One construction of the merged values: a preset may set what the entry's switch then undoes
    # (cpu-safe's speed guard under fusion-no-cewm), which no config in between could hold.
    values = {**preset_values(entry, preset), **entry.overrides, **dict(overrides or {})}
    config = config_from_dict(entry.cls.config_cls, values)
    if steps is not None:
        if steps <= 0:
            raise UserError(f"--steps must be positive, got {steps}")
        config = dataclasses.replace(config, steps=int(steps))
    return config


def config_to_dict(config: AlgoConfig) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()}


def parse_overrides(pairs: list[str], flag: str = "--set") -> dict[str, Any]:
    """``["context_length=5", "modalities=[state]"]`` -> dict, values parsed as YAML scalars/lists."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or not key.strip():
            raise UserError(f"{flag} expects KEY=VALUE, got {pair!r}")
        out[key.strip()] = yaml.safe_load(raw)
    return out
