"""AppConfig: every room's config composed into one tree, loadable from YAML.

Each room owns its config dataclass (TsdfConfig in fusion/, StereoVOConfig in pose/, ...);
this module only composes them, converts to/from plain dicts, and applies CLI overrides.
A YAML file may set any subset of fields; unknown keys are an error naming the key path.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from tsmap.core import ConfigError


def to_dict(obj) -> dict:
    """A dataclass tree as plain dicts/lists (YAML- and JSON-safe)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _coerce(value, annotation, where: str):
    """Check/convert a YAML value against a field annotation (scalars, optionals, dataclasses)."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(annotation)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: invalid value {value!r}")
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return from_dict(annotation, value, where)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        (inner, *_) = typing.get_args(annotation) or (typing.Any,)
        out = [_coerce(v, inner, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if annotation is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true/false, got {value!r}")
    if annotation is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if annotation is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if annotation is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    return value


def from_dict(cls, data: dict, where: str = ""):
    """Build dataclass ``cls`` from a (partial) dict; missing fields keep their defaults."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        path = f"{where}." if where else ""
        raise ConfigError(
            f"unknown config key {path}{unknown[0]} (known: {', '.join(sorted(names))})"
        )
    base = cls()
    kwargs = {}
    for key, value in data.items():
        sub = f"{where}.{key}" if where else key
        current = getattr(base, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            kwargs[key] = merge(current, value, sub)
        else:
            kwargs[key] = _coerce(value, hints[key], sub)
    return dataclasses.replace(base, **kwargs)


def merge(obj, data: dict, where: str = ""):
    """A copy of dataclass ``obj`` with the fields in ``data`` replaced (recursively)."""
    hints = typing.get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    kwargs = {}
    for key, value in data.items():
        sub = f"{where}.{key}" if where else key
        if key not in names:
            raise ConfigError(f"unknown config key {sub} (known: {', '.join(sorted(names))})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            kwargs[key] = merge(current, value, sub)
        else:
            kwargs[key] = _coerce(value, hints[key], sub)
    return dataclasses.replace(obj, **kwargs)


def load_yaml(path: Path) -> dict:
    """Read a YAML mapping; errors name the file."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f" (line {mark.line + 1})" if mark is not None else ""
        raise ConfigError(f"{path}: not valid YAML{line}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of config sections at the top level")
    return data


def _room_configs():
    # Imported here so that `tsmap --help` never pays for torch/open3d.
    from tsmap.depth.sgbm import SgbmConfig
    from tsmap.fusion.tsdf import TsdfConfig
    from tsmap.pose.kiss import KissIcpConfig
    from tsmap.pose.stereo_vo import StereoVOConfig
    from tsmap.viewers.rerun_viewer import RerunConfig

    return SgbmConfig, TsdfConfig, KissIcpConfig, StereoVOConfig, RerunConfig
