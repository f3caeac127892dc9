"""Frozen-dataclass options from presets, ``--set key=value`` overrides and command-line flags.

A preset is a YAML file named by kind and name (``load_options(RunOptions, "run", "loose")``
reads ``configs/run/loose.yaml``, which ships inside the package) or given as a path. Every
override, whether ``--set matching.mutual_nn=true`` or a flag, is a dotted key; unknown keys are
rejected. Defaults live only in the dataclasses: a key no preset or override sets keeps its
dataclass default.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Iterable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

import yaml

from .errors import ConfigError

T = TypeVar("T")


def from_mapping(cls: type[T], values: dict[str, Any]) -> T:
    """Instantiate the dataclass ``cls`` from ``values``; nested dataclasses from nested dicts."""
    if not isinstance(values, dict):
        raise ConfigError(f"{cls.__name__} expects a mapping, got {type(values).__name__}")
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ConfigError(
            f"unknown {cls.__name__} key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}"
        )
    hints = typing.get_type_hints(cls)
    kwargs = {name: _convert(hints[name], value, name) for name, value in values.items()}
    try:
        return cls(**kwargs)
    except TypeError as error:
        raise ConfigError(f"{cls.__name__}: {error}") from None


def _convert(hint: Any, value: Any, name: str) -> Any:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint) and isinstance(value, dict):
        return from_mapping(hint, value)
    if origin is tuple and isinstance(value, list | tuple):
        return tuple(value)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None:
            return None
        return _convert(options[0], value, name) if len(options) == 1 else value
    if hint is Path and isinstance(value, str):
        return Path(value).expanduser()
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if hint in (int, float, str, bool) and not isinstance(value, hint):
        raise ConfigError(f"{name} must be {hint.__name__}, got {value!r}")
    return value


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping; a missing or malformed file is a ConfigError."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise ConfigError(f"{path} is not valid YAML: {error}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path} must hold a mapping at the top level")
    return data


def presets(kind: str) -> list[str]:
    """Names of the presets of one kind (``run``, ``verify``, ``model``, ``train``, ``data``)."""
    folder = resources.files("scnet_sfm") / "configs" / kind
    if not folder.is_dir():
        return []
    return sorted(
        item.name.removesuffix(".yaml") for item in folder.iterdir() if item.name.endswith(".yaml")
    )


def preset_path(kind: str, name_or_path: str | Path) -> Path:
    """The YAML file of a preset: a shipped preset by name, or a path to any YAML file."""
    path = Path(name_or_path).expanduser()
    if path.suffix in (".yaml", ".yml") or path.is_file():
        return path
    shipped = Path(str(resources.files("scnet_sfm") / "configs" / kind / f"{name_or_path}.yaml"))
    if not shipped.is_file():
        known = ", ".join(presets(kind)) or "none"
        raise ConfigError(
            f"no {kind} preset named {name_or_path!r}; known: {known} (or a .yaml path)"
        )
    return shipped


def load_options(
    cls: type[T],
    kind: str,
    config: str | Path | None = None,
    overrides: Iterable[str] = (),
    flags: Mapping[str, Any] | None = None,
) -> T:
    """``cls`` from a preset (or its defaults), then ``--set`` overrides, then flags.

    ``flags`` maps dotted keys to values; None values are left out, so that unset command-line
    flags keep the preset's values.
    """
    values = load_yaml(preset_path(kind, config)) if config is not None else {}
    values = apply_overrides(values, overrides)
    for key, value in (flags or {}).items():
        if value is not None:
            set_dotted(values, key, value)
    return from_mapping(cls, values)


def apply_overrides(values: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """Apply ``a.b=value`` overrides (value parsed as YAML) to a nested mapping copy."""
    result = yaml.safe_load(yaml.safe_dump(values)) or {}
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"override {item!r} must look like key=value")
        set_dotted(result, key, yaml.safe_load(raw))
    return result


def set_dotted(values: dict[str, Any], key: str, value: Any) -> None:
    """``values[a][b] = value`` for the key ``a.b``, making missing sections."""
    *parents, leaf = key.split(".")
    node = values
    for parent in parents:
        node = node.setdefault(parent, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{key}: {parent} is not a mapping")
    node[leaf] = value


def plain(options: Any) -> Any:
    """Options (a dataclass, or what it holds) as plain data that safe YAML and JSON can hold:
    dataclasses to dicts, tuples to lists, paths to strings, recursively."""
    if dataclasses.is_dataclass(options) and not isinstance(options, type):
        return {f.name: plain(getattr(options, f.name)) for f in dataclasses.fields(options)}
    if isinstance(options, Path):
        return str(options)
    if isinstance(options, dict):
        return {key: plain(value) for key, value in options.items()}
    if isinstance(options, list | tuple):
        return [plain(value) for value in options]
    return options
