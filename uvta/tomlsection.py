"""TOML files into checked dataclasses: the one loader every config file of the project uses.

A section is a table whose keys are a dataclass's fields. An unknown key, a value of the wrong
type or a value the dataclass's own checks reject (`ValueError` in `__post_init__`) is one line
naming the file, the line (when the text is known), the section and the key.
"""

from __future__ import annotations

import dataclasses
import re
import sys
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - 3.10 only
    import tomli as tomllib

_NAMES = {int: "an integer", float: "a number", str: "a string", bool: "true/false"}


def read_toml(path: Path, error: Callable[[str], Exception]) -> tuple[dict[str, Any], str]:
    """The parsed document and its text; raises `error(why)` when it cannot be read."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error("file not found; check the path") from None
    except IsADirectoryError:
        raise error("is a folder; give a TOML file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise error(f"cannot read it ({e})") from None
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as e:
        raise error(f"not valid TOML ({e})") from None


def line_of(text: str, section: str, key: str | None = None) -> int:
    """1-based line of `key` inside `[section]` (or of the header), 0 when not found."""
    current = None
    for n, line in enumerate(text.splitlines(), 1):
        stripped = line.split("#", 1)[0].strip()
        header = re.fullmatch(r"\[\s*([A-Za-z0-9_.-]+)\s*\]", stripped)
        if header:
            current = header.group(1)
            if key is None and current == section:
                return n
            continue
        if current == section and key and re.match(rf"{re.escape(key)}\s*=", stripped):
            return n
    return 0


def type_name(kind: Any) -> str:
    """How a message names a field's type."""
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        return " or ".join(type_name(a) for a in typing.get_args(kind) if a is not type(None))
    if typing.get_origin(kind) in (tuple, list):
        return f"a list of {type_name(typing.get_args(kind)[0]).removeprefix('a ')}s"
    return _NAMES.get(kind, getattr(kind, "__name__", str(kind)))


def checked(value: Any, kind: Any) -> tuple[bool, Any]:
    """(ok, value as `kind`): ints become floats where a number is asked, lists tuples where a
    tuple is; booleans are never numbers."""
    origin = typing.get_origin(kind)
    if origin in (typing.Union, types.UnionType):
        for alternative in typing.get_args(kind):
            if alternative is type(None) and value is None:
                return True, None
            ok, v = checked(value, alternative)
            if ok:
                return True, v
        return False, None
    if origin in (tuple, list):
        if not isinstance(value, list):
            return False, None
        items = [checked(v, typing.get_args(kind)[0]) for v in value]
        if not all(ok for ok, _ in items):
            return False, None
        values = [v for _, v in items]
        return True, tuple(values) if origin is tuple else values
    if kind is Any:
        return True, value
    if isinstance(value, bool) != (kind is bool):
        return False, None
    if kind is float and isinstance(value, int | float):
        return True, float(value)
    return (True, value) if isinstance(value, kind) else (False, None)


def section(
    cls: type,
    values: Any,
    name: str,
    *,
    error: type[Exception],
    where: str,
    text: str | None = None,
    skip: tuple[str, ...] = (),
) -> Any:
    """`cls(**values)` after checking every key against the dataclass's fields and types.

    `where` starts every message (a file name); with `text` the line of the key is added.
    Fields named in `skip` are not settable from the file."""

    def place(key: str | None) -> str:
        line = line_of(text, name, key) if text is not None else 0
        return f"{where}:{line}" if line else where

    if not isinstance(values, dict):
        raise error(f"{place(None)}: '{name}' must be a table [{name}]")
    hints = typing.get_type_hints(cls)
    known = [f.name for f in dataclasses.fields(cls) if f.name not in skip and f.init]
    out = {}
    for key, value in values.items():
        if key not in known:
            raise error(
                f"{place(key)}: unknown key '{key}' in [{name}]; known keys: {', '.join(known)}"
            )
        ok, v = checked(value, hints[key])
        if not ok:
            raise error(f"{place(key)}: [{name}] {key} = {value!r} must be {type_name(hints[key])}")
        out[key] = v
    try:
        return cls(**out)
    except (ValueError, TypeError) as e:
        raise error(f"{place(None)}: [{name}] {e}") from None
