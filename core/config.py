"""The convention every room's config dataclass keeps.

Each config is a dataclass with a docstring under every field. Fields with a fixed set of
values are typed ``Literal[...]``; ``__post_init__`` calls :func:`check_literals` and then
checks the rest, raising :meth:`ConfigError.field` with the field's own name. Validation
therefore runs wherever a config is made, ``dataclasses.replace`` included, and the YAML
loader prefixes the section's path to the key.
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing

from .errors import ConfigError


@functools.cache
def _literal_fields(cls: type) -> tuple[tuple[str, tuple, bool], ...]:
    """(name, allowed values, None allowed) of every Literal-typed field of ``cls``."""
    out = []
    for name, hint in typing.get_type_hints(cls).items():
        optional = False
        origin = typing.get_origin(hint)
        if origin in (typing.Union, types.UnionType):
            args = [a for a in typing.get_args(hint) if a is not type(None)]
            optional = len(args) < len(typing.get_args(hint))
            if len(args) != 1:
                continue
            hint = args[0]
        if typing.get_origin(hint) is typing.Literal:
            out.append((name, typing.get_args(hint), optional))
    return tuple(out)


def check_literals(config: object) -> None:
    """ConfigError naming the first Literal-typed field whose value is not one it allows."""
    for name, allowed, optional in _literal_fields(type(config)):
        value = getattr(config, name)
        if value is None and optional:
            continue
        if value not in allowed:
            raise ConfigError.field(name, value, "one of " + ", ".join(map(str, allowed)))


def choices(cls: type, name: str) -> tuple:
    """The values a Literal-typed field of dataclass ``cls`` allows."""
    for field, allowed, _ in _literal_fields(cls):
        if field == name:
            return allowed
    raise KeyError(f"{cls.__name__}.{name} is not a Literal-typed field")


def is_config(obj: object) -> bool:
    """A config dataclass instance (not the class itself)."""
    return dataclasses.is_dataclass(obj) and not isinstance(obj, type)
