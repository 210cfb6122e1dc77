"""Configuration <-> plain data: nested dicts, YAML files and ``section.field=value`` overrides.

:func:`to_dict` / :func:`from_dict` convert a config dataclass to and from a nested dict (YAML on disk through
:func:`save_yaml` / :func:`load_yaml`), and :func:`apply_overrides` applies ``section.field=value`` strings from
the command line. Unknown keys, wrong types and values rejected by a dataclass' validation raise
:class:`~cmrl_ti.config.base.ConfigError` naming the dotted key, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from ..fileio import read_text
from . import Config
from .base import ConfigError, check
from .sim import camera_profile


def to_dict(cfg: Any) -> dict[str, Any]:
    """Nested plain dict of a config dataclass (tuples become lists, ready for YAML/JSON)."""

    def plain(v: Any) -> Any:
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(dataclasses.asdict(cfg))


def _convert(tp: Any, value: Any, key: str) -> Any:
    """Convert a plain value to the annotated type ``tp``, raising ConfigError naming ``key``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, prefix=key)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for alt in (a for a in args if a is not type(None)):
            try:
                return _convert(alt, value, key)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{key}: invalid value {value!r}")
    if origin is tuple:
        check(isinstance(value, (list, tuple)), key, f"expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{key}[{i}]") for i, v in enumerate(value))
        check(len(value) == len(args), key, f"expected {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if tp is bool:
        check(isinstance(value, bool), key, f"expected true/false, got {value!r}")
        return value
    if tp is int:
        check(isinstance(value, int) and not isinstance(value, bool), key, f"expected an integer, got {value!r}")
        return value
    if tp is float:
        check(isinstance(value, (int, float)) and not isinstance(value, bool), key,
               f"expected a number, got {value!r}")
        check(math.isfinite(value), key, f"must be finite, got {value!r}")
        return float(value)
    if tp is str:
        check(isinstance(value, str), key, f"expected a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported field type {tp!r}")


def from_dict(cls: type, data: Mapping[str, Any] | None, prefix: str = "") -> Any:
    """Build the dataclass ``cls`` from a nested dict; missing keys keep their defaults.

    Raises:
        ConfigError: on unknown keys, wrong types or values rejected by the dataclass' validation, naming
            the dotted key (for example ``camera.hfov_deg: must be in (0, 179), got 200``).
    """
    data = {} if data is None else data
    dotted = (lambda k: f"{prefix}.{k}" if prefix else k)
    if not isinstance(data, Mapping):
        raise ConfigError(f"{prefix or 'config'}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{dotted(unknown[0])}: unknown key; valid keys here: {', '.join(sorted(names))}")
    kwargs = {}
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for name, value in data.items():
        default = _field_default(fields[name])
        if dataclasses.is_dataclass(hints[name]) and dataclasses.is_dataclass(default) and isinstance(value, Mapping):
            value = _merged(to_dict(default), value)  # a partial section keeps the field's own defaults
        kwargs[name] = _convert(hints[name], value, dotted(name))
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{prefix}.{exc}" if prefix else str(exc)) from None


def _field_default(f: dataclasses.Field) -> Any:
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None if f.default is dataclasses.MISSING else f.default


def _merged(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``over`` on top of ``base``, section by section."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merged(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else v
    return out


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``a.b.c=value`` strings (value parsed as YAML) to a nested dict, returning a new dict."""
    out = copy.deepcopy(data)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected KEY=VALUE, e.g. camera.width_px=48")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{key}: {part} is not a section")
        try:
            node[parts[-1]] = _parse_value(raw)
        except yaml.YAMLError as exc:
            problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
            raise ConfigError(f"override {item!r}: the value is not valid YAML ({problem})") from None
    return out


def _parse_value(raw: str) -> Any:
    """YAML value of an override; ``1e-3`` is a number here (YAML 1.1 reads it as a string)."""
    value = yaml.safe_load(raw)
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


def load_config(path: str | Path | None = None, overrides: list[str] | None = None,
                profile: str | None = None) -> Config:
    """Defaults, then a YAML file, then ``key=value`` overrides; the camera starts from its named profile."""
    data: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        if path.is_dir():
            raise ConfigError(f"config file {path} is a folder, not a file")
        if not path.is_file():
            raise ConfigError(f"config file {path} does not exist")
        try:
            loaded = yaml.safe_load(read_text(path, "config file"))
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
            problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
            raise ConfigError(f"config file {path}: not valid YAML{where}: {problem}") from None
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        if loaded is not None and not isinstance(loaded, dict):
            raise ConfigError(f"config file {path}: top level must be a mapping")
        data = loaded or {}
    data = apply_overrides(data, overrides or [])
    # The camera section starts from its named profile (``--profile`` wins over the file's), then the
    # section's other keys apply on top, so `camera: {profile: paper, max_range_m: 12}` means what it says.
    camera = data.get("camera") or {}
    if not isinstance(camera, dict):
        raise ConfigError(f"camera: expected a mapping, got {camera!r}")
    name = profile or camera.get("profile")
    if name is not None:
        data["camera"] = {**to_dict(camera_profile(name)), **camera, "profile": name}
    return from_dict(Config, data)


def save_yaml(cfg: Any, path: str | Path) -> None:
    """Write a config dataclass as YAML."""
    Path(path).write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))


def load_yaml(cls: type, path: str | Path) -> Any:
    """Read a config dataclass of type ``cls`` from YAML."""
    return from_dict(cls, yaml.safe_load(Path(path).read_text()))
