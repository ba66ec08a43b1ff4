"""Typed, frozen dataclass configs loaded from YAML, with ``key=value`` overrides.

Generic: any (nested) dataclass works, so the stereo, MVS and training configs share this loader.

* ``load_config(StereoConfig, "configs/stereo/official_v1_1.yaml", ["iters=16", "update.cell_aliasing=false"])``
* Unknown keys (in the file or in an override) raise :class:`MochaFormatError` naming the key and the
  accepted ones; values are checked against the field types (int, float, bool, str, tuples, Literal,
  nested dataclasses, Optional).
* Override values are parsed as YAML scalars/flow sequences (``a=[1,2]``, ``b=true``), never ``eval``.
* A renamed field keeps loading under its old name: a config class lists ``RENAMED = {old: new}``
  (a ``ClassVar``), and files, overrides and embedded checkpoint configs may use either name (not both).
* :func:`resolve_iters`: the update iterations of one call, given or the head config's ``iters``.
"""

from __future__ import annotations

import dataclasses
import os
import types
import typing
from typing import Any, Literal, TypeVar, get_args, get_origin

import yaml

from mocha_mvs.errors import MochaFormatError, MochaInputError

__all__ = ["load_config", "config_from_dict", "config_to_dict", "apply_overrides", "current_keys", "check_iters",
           "resolve_iters"]

T = TypeVar("T")


def _convert(value: Any, tp: Any, where: str, path: str):
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is typing.Union or (types.UnionType is not None and isinstance(tp, types.UnionType)):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(value, a, where, path)
            except MochaFormatError:
                pass
        raise MochaFormatError(path, f"{where}: {value!r} does not fit {tp}")
    if origin is Literal:
        if value not in get_args(tp):
            raise MochaFormatError(path, f"{where}: expected one of {list(get_args(tp))}, got {value!r}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise MochaFormatError(path, f"{where}: expected a list, got {value!r}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise MochaFormatError(path, f"{where}: expected {len(args)} items, got {len(value)}")
            items = [_convert(v, a, f"{where}[{i}]", path) for i, (v, a) in enumerate(zip(value, args))]
        else:
            a = args[0] if args else Any
            items = [_convert(v, a, f"{where}[{i}]", path) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise MochaFormatError(path, f"{where}: expected a mapping, got {value!r}")
        return config_from_dict(tp, value, path, prefix=f"{where}.")
    if tp is bool:
        if not isinstance(value, bool):
            raise MochaFormatError(path, f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise MochaFormatError(path, f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise MochaFormatError(path, f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise MochaFormatError(path, f"{where}: expected a string, got {value!r}")
        return value
    return value


def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def current_keys(cls, data: dict, path: str = "<config>", prefix: str = "") -> dict:
    """``data`` with the old names of ``cls``'s renamed fields (``cls.RENAMED``) replaced by today's, in place
    of the old key; only the top level (nested sections are renamed as they are built).

    >>> class C:
    ...     RENAMED = {"old": "new"}
    >>> current_keys(C, {"a": 0, "old": 1})
    {'a': 0, 'new': 1}
    """
    renamed = getattr(cls, "RENAMED", None) or {}
    if not renamed:
        return data
    out = {}
    for key, value in data.items():
        new = renamed.get(key, key)
        if new in out or (new != key and new in data):
            raise MochaFormatError(path, f"{prefix}{key!r} is the old name of {prefix}{new!r}; give only one of them")
        out[new] = value
    return out


def _current_dotted_key(cls, dotted: str) -> str:
    """An override's dotted key with each renamed part (of the dataclass sections along it) in today's name."""
    parts = []
    for part in dotted.split("."):
        if cls is not None and dataclasses.is_dataclass(cls):
            part = (getattr(cls, "RENAMED", None) or {}).get(part, part)
            hint = _hints(cls).get(part)
            cls = hint if dataclasses.is_dataclass(hint) else None
        parts.append(part)
    return ".".join(parts)


def config_from_dict(cls: type[T], data: dict, path: str = "<config>", prefix: str = "") -> T:
    """Build dataclass ``cls`` from a (nested) dict; missing keys keep their defaults."""
    if not isinstance(data, dict):
        raise MochaFormatError(path, f"expected a mapping at the top level, got {type(data).__name__}")
    data = current_keys(cls, data, path, prefix)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = _hints(cls)
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise MochaFormatError(path, f"unknown key {prefix}{unknown[0]!r}; accepted: {', '.join(fields)}")
    kwargs = {k: _convert(v, hints[k], f"{prefix}{k}", path) for k, v in data.items()}
    return cls(**kwargs)


def config_to_dict(cfg) -> dict:
    """Plain nested dict (tuples become lists) suitable for YAML/JSON."""

    def plain(v):
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v

    return plain(cfg)


def _set_nested(d: dict, dotted: str, value) -> None:
    keys = dotted.split(".")
    for k in keys[:-1]:
        d = d.setdefault(k, {})
        if not isinstance(d, dict):
            raise MochaInputError(f"override {dotted!r}: {k!r} is not a section")
    d[keys[-1]] = value


def apply_overrides(cls: type[T], cfg: T, overrides: list[str] | None, source: str = "<overrides>") -> T:
    """Return a new config with ``key=value`` overrides (dotted keys for nested sections)."""
    if not overrides:
        return cfg
    data = config_to_dict(cfg)
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise MochaInputError(f"override {item!r}: expected key=value")
        try:
            value = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError as e:
            raise MochaInputError(f"override {item!r}: cannot parse the value ({e.__class__.__name__})") from e
        _set_nested(data, _current_dotted_key(cls, key.strip()), value)
    return config_from_dict(cls, data, source)


def load_config(cls: type[T], path: str | os.PathLike | None = None, overrides: list[str] | None = None) -> T:
    """Load ``cls`` from a YAML file (or its defaults when ``path`` is None) and apply overrides."""
    if path is None:
        cfg = cls()
    else:
        p = os.fspath(path)
        if not os.path.isfile(p):
            raise MochaInputError(f"{p}: config file not found")
        with open(p) as f:
            try:
                data = yaml.safe_load(f)
            except yaml.YAMLError as e:
                line = getattr(getattr(e, "problem_mark", None), "line", None)
                raise MochaFormatError(p, "not valid YAML", None if line is None else line + 1) from e
        cfg = config_from_dict(cls, data or {}, p)
    return apply_overrides(cls, cfg, overrides)


def check_iters(iters: int | None) -> int | None:
    """``iters`` unchanged: None (the config's) or at least 1; anything else is a user error.

    >>> check_iters(None), check_iters(3)
    (None, 3)
    >>> check_iters(0)
    Traceback (most recent call last):
    ...
    mocha_mvs.errors.MochaInputError: --iters must be >= 1, got 0
    """
    # The message names the option because every caller passes a user's --iters through.
    if iters is not None and iters < 1:
        raise MochaInputError(f"--iters must be >= 1, got {iters}")
    return iters


def resolve_iters(config, iters: int | None = None) -> int:
    """The update iterations a forward runs: ``iters`` if given (checked), else ``config.iters``.

    ``config`` is a head config (a checkpoint's ``model.config``) or its class (the default of a new
    config), so each head's default is written once, in its config.

    >>> from types import SimpleNamespace
    >>> resolve_iters(SimpleNamespace(iters=32)), resolve_iters(SimpleNamespace(iters=32), 4)
    (32, 4)
    """
    return config.iters if check_iters(iters) is None else iters
