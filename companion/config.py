"""Typed, validated configuration: YAML mapping -> frozen dataclasses.

The schema is the dataclasses themselves: every field has a type hint and a default, so
``config.yaml`` only needs the keys a user wants to change. :func:`from_mapping` checks
each key against the dataclass (unknown keys are errors, never silently ignored), coerces
ints to floats where a float is expected, recurses into nested dataclasses, and reports
the full key path (``sim.imu.accel_noise_density``) in every :class:`ConfigError`.
Dataclasses validate their own ranges in ``__post_init__`` by raising ``ValueError``;
the message is re-raised as a ``ConfigError`` naming the section.

The configuration is modular: :data:`TOP_LEVEL_SECTIONS` names every top-level section the
project knows (``sim``: the simulator tools; ``service``: the companion daemon; ``filters``:
the estimator's ``FilterConfig``). A program validates the sections it understands with
:func:`load_sections`; every loader refuses a top-level key outside the registry (with a
"did you mean" suggestion), as :func:`from_mapping` refuses unknown keys inside a section.
A file that is not UTF-8 YAML is a :class:`ConfigError` naming the file.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml

from dynest.companion.errors import ConfigError

__all__ = [
    "TOP_LEVEL_SECTIONS",
    "ConfigError",
    "check_sections",
    "did_you_mean",
    "from_mapping",
    "load_sections",
    "load_yaml",
    "to_mapping",
]

# Every top-level section of config.yaml, whichever program reads it. A key outside this
# registry is an error in every loader (a misspelt ``simm:`` must never fall back to the
# defaults silently).
TOP_LEVEL_SECTIONS: tuple[str, ...] = ("sim", "service", "filters")

T = TypeVar("T")


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp)


def did_you_mean(unknown: list[str], valid: Any) -> str:
    """`` (did you mean 'sim'?)`` for the unknown names with a close valid one, else ``""``."""
    valid = sorted(map(str, valid))
    hints = []
    for word in unknown:
        close = difflib.get_close_matches(word, valid, n=1, cutoff=0.6)
        if close:
            hints.append((word, close[0]))
    if not hints:
        return ""
    if len(unknown) == 1:
        return f" (did you mean {hints[0][1]!r}?)"
    return " (did you mean " + ", ".join(f"{c!r} for {w!r}" for w, c in hints) + "?)"


def _coerce(value: Any, tp: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        present = [a for a in args if a is not type(None)]
        if len(present) == 1:  # ``X | None``: X's own error, naming the key inside it
            return _coerce(value, present[0], path)
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, path)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{path}: {value!r} matches none of {[_type_name(a) for a in args]}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{path}: {value!r} is not one of {list(args)}")
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path}: expected a mapping, got {type(value).__name__}")
        return from_mapping(tp, value, path)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{path}: expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path}: expected {len(args)} items, got {len(value)}")
        pairs = enumerate(zip(value, args, strict=True))
        return tuple(_coerce(v, a, f"{path}[{i}]") for i, (v, a) in pairs)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{path}: expected a finite number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{path}: unsupported field type {_type_name(tp)}")  # pragma: no cover


def from_mapping(cls: type[T], data: Mapping[str, Any] | None, path: str = "") -> T:
    """Build the frozen dataclass ``cls`` from ``data``, validating every key and value."""
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path or '<root>'}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(map(str, data)) - set(fields))
    if unknown:
        where = path or "<root>"
        raise ConfigError(
            f"{where}: unknown key(s) {unknown}{did_you_mean(unknown, fields)}; "
            f"valid keys are {sorted(fields)}"
        )
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(value, hints[name], f"{path}.{name}" if path else name)
    missing = sorted(
        name for name, f in fields.items()
        if name not in data
        and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    )
    if missing:
        raise ConfigError(f"{path or '<root>'}: missing required key(s) {missing}")
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{path or '<root>'}: {exc}") from exc


def to_mapping(obj: Any) -> Any:
    """Inverse of :func:`from_mapping`: plain dicts/lists, ready for YAML."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_mapping(v) for v in obj]
    return obj


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping; a missing, unreadable, non-UTF-8 or malformed file is a
    ConfigError naming the file (one line)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{p}: not a UTF-8 text file (byte 0x{exc.object[exc.start]:02x} at offset "
            f"{exc.start}); a configuration is UTF-8 YAML"
        ) from exc
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read configuration: {exc.strerror or exc}") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: malformed YAML: {_yaml_problem(exc)}") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: top level must be a mapping, got {type(data).__name__}")
    return data


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """PyYAML's multi-line message as one line: the problem and where it is."""
    problem = getattr(exc, "problem", None)
    mark = getattr(exc, "problem_mark", None)
    if problem is None:
        return " ".join(str(exc).split())
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    return f"{where}{' '.join(str(problem).split())}"


def check_sections(
    data: Mapping[str, Any], source: str | Path | None = None,
    registry: Collection[str] = TOP_LEVEL_SECTIONS,
) -> None:
    """Refuse top-level keys outside ``registry`` (``source``: the file, for the message)."""
    unknown = sorted(set(map(str, data)) - set(registry))
    if unknown:
        where = f"{source}: " if source is not None else ""
        noun = "section" if len(unknown) == 1 else "sections"
        names = repr(unknown[0]) if len(unknown) == 1 else str(unknown)
        raise ConfigError(
            f"{where}unknown top-level {noun} {names}{did_you_mean(unknown, registry)}; "
            f"valid sections are {sorted(registry)}"
        )


def load_sections(
    data: Mapping[str, Any], sections: Mapping[str, type | None],
    source: str | Path | None = None, registry: Collection[str] = TOP_LEVEL_SECTIONS,
) -> dict[str, Any]:
    """Validate each top-level section of ``data`` against its dataclass.

    ``sections`` maps the sections this program reads to their dataclass (``None``: known
    but skipped). A section absent from the file gets the dataclass defaults; the other
    sections of ``registry`` (default :data:`TOP_LEVEL_SECTIONS`) are skipped; any other
    top-level key is an error (:func:`check_sections`).
    """
    foreign = sorted(set(sections) - set(registry))
    if foreign:  # a programming error, not a user's
        raise ValueError(f"sections {foreign} are not registered in {sorted(registry)}")
    check_sections(data, source, registry)
    out: dict[str, Any] = {}
    for key, cls in sections.items():
        if cls is None:
            continue
        section = data.get(key)
        if section is not None and not isinstance(section, Mapping):
            where = f"{source}: " if source is not None else ""
            raise ConfigError(f"{where}{key}: expected a mapping, got {type(section).__name__}")
        out[key] = from_mapping(cls, section, key)
    return out
