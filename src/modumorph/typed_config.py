"""Typed dataclass configs: YAML in and out, dotted command-line overrides, strict keys.

Configs are plain (nested) frozen dataclasses passed explicitly to whoever needs them; nothing
reads a global. Unknown keys are rejected with the closest valid name, because a silently
ignored typo (``ppo.kl_treshold=0.03``) wastes a training run.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from modumorph.errors import ConfigError

T = TypeVar("T")


def to_dict(cfg: Any) -> dict:
    """A nested plain dict (YAML-safe) of a dataclass config."""
    out = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            value = to_dict(value)
        elif isinstance(value, tuple):
            value = list(value)
        elif isinstance(value, Path):
            value = str(value)
        out[f.name] = value
    return out


def _closest(name: str, options: list[str]) -> str:
    match = difflib.get_close_matches(name, options, n=1, cutoff=0.5)
    return f" (did you mean '{match[0]}'?)" if match else ""


def unknown_key_error(key: str, options: list[str], where: str = "") -> ConfigError:
    prefix = f"{where}." if where else ""
    valid = ", ".join(sorted(options))
    return ConfigError(
        f"unknown config key '{prefix}{key}'{_closest(key, options)}; valid keys: {valid}"
    )


def _number(text: str) -> Any:
    """``"1e-5"`` -> 1e-05: YAML 1.1 (PyYAML) reads exponents without a dot as strings, in
    config files and overrides alike. Anything else is returned unchanged."""
    try:
        number = float(text)
    except ValueError:
        return text
    if number.is_integer() and not any(c in text.lower() for c in ".en"):
        return int(number)
    return number


def _coerce(value: Any, hint: Any, key: str) -> Any:
    """Check and convert a YAML/CLI value to the field's declared type."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{key}: invalid value {value!r}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        args = typing.get_args(hint)
        inner = args[0] if args else Any
        return tuple(_coerce(v, inner, key) for v in value)
    if hint is Any:
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if hint in (int, float) and isinstance(value, str):
        value = _number(value)  # YAML reads 1e-5 (no dot) as a string
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int | float) or int(value) != value:
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return int(value)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    if hint is Path:
        return Path(value)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {value!r}")
        return from_dict(hint, value, where=key)
    return value


def from_dict(cls: type[T], data: dict, where: str = "", base: T | None = None) -> T:
    """Build ``cls`` from a nested dict, starting from ``base`` (or the defaults)."""
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    current = base if base is not None else cls()
    changes = {}
    for key, value in data.items():
        if key not in names:
            raise unknown_key_error(key, names, where)
        full = f"{where}.{key}" if where else key
        hint = hints[key]
        sub = getattr(current, key)
        if dataclasses.is_dataclass(sub) and isinstance(value, dict):
            changes[key] = from_dict(type(sub), value, where=full, base=sub)
        else:
            changes[key] = _coerce(value, hint, full)
    try:
        return dataclasses.replace(current, **changes)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where or cls.__name__}: {exc}") from None


def parse_overrides(items: list[str]) -> dict:
    """``["ppo.kl_threshold=0.03", "seed=2"]`` -> nested dict (values parsed as YAML)."""
    nested: dict = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override '{item}': expected KEY=VALUE, e.g. ppo.epochs=4")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw) if raw != "" else ""
        except yaml.YAMLError:
            value = raw
        node = nested
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override '{item}': '{part}' is not a section")
        node[parts[-1]] = value
    return nested


def load_yaml(path: str | Path) -> dict:
    """Read a YAML mapping with a one-line error for missing or malformed files."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file does not exist") from None
    except (OSError, yaml.YAMLError) as exc:
        first = str(exc).strip().splitlines()[0]
        raise ConfigError(f"{path}: cannot read YAML config ({first})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a config file must be a YAML mapping")
    return data


def save_yaml(cfg: Any, path: str | Path) -> None:
    """Write a config as YAML, atomically."""
    from modumorph.fileio import write_text_atomic

    write_text_atomic(path, yaml.safe_dump(to_dict(cfg), sort_keys=False))
