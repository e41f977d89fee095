"""Dotted command-line overrides of a teacher config: ``ppo.learning_rate=1e-3
env.obstacles=false`` becomes a new Config, each value coerced to its field's type.

`env.*` keys are checked and coerced against pentapede's EnvConfig; an unknown key is
refused with the closest field names, and the result goes through `config.validate`.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from collections.abc import Sequence
from typing import Any

from pentapede.config import EnvConfig
from teacher.config import Config, ConfigError, validate

_TRUE = {"true", "1", "yes", "on"}
_FALSE = {"false", "0", "no", "off"}


def _coerce(text: str, hint: Any, name: str) -> Any:
    """Parse `text` as the type `hint` (bool, int, float, str, tuple[int, ...], X | None)."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if text.lower() in ("none", "null"):
            if type(None) in args:
                return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(text, inner[0], name)
    if hint is bool:
        low = text.lower()
        if low in _TRUE:
            return True
        if low in _FALSE:
            return False
        raise ConfigError(f"{name}: expected a bool (true/false), got {text!r}")
    if hint is int:
        try:
            return int(text)
        except ValueError:
            pass
        try:
            value = float(text)
        except ValueError:
            raise ConfigError(f"{name}: expected an int, got {text!r}") from None
        if not value.is_integer():
            raise ConfigError(f"{name}: expected an int, got {text!r}")
        return int(value)
    if hint is float:
        try:
            return float(text)
        except ValueError:
            raise ConfigError(f"{name}: expected a float, got {text!r}") from None
    if hint is str:
        return text
    if origin is tuple:
        body = text.strip().strip("[]()")
        items = [s for s in (p.strip() for p in body.split(",")) if s]
        return tuple(_coerce(s, args[0], name) for s in items)
    raise ConfigError(f"{name}: cannot parse a value of type {hint}")


def _env_hints() -> dict[str, Any]:
    """EnvConfig's fields and their types, to check and coerce `env.*` overrides."""
    hints = typing.get_type_hints(EnvConfig)
    return {f.name: hints[f.name] for f in dataclasses.fields(EnvConfig)}


def _unknown(key: str, field: str, names, where: str) -> ConfigError:
    """The refusal of an unknown override: the closest names, not all of them."""
    close = difflib.get_close_matches(field, list(names), n=3)
    hint = f"did you mean {', '.join(close)}?" if close else "--print-config lists the fields"
    return ConfigError(f"unknown override {key!r}: no {where} field {field!r}; {hint}")


def apply_overrides(cfg: Config, overrides: Sequence[str]) -> Config:
    """Return `cfg` with each `section.field=value` applied; raise ConfigError if bad."""
    sections = {f.name for f in dataclasses.fields(cfg) if f.name not in ("preset", "env")}
    env = dict(cfg.env)
    changes: dict[str, dict[str, Any]] = {}
    env_hints = _env_hints()
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form section.field=value")
        key, text = item.split("=", 1)
        key = key.strip()
        if "." not in key:
            raise ConfigError(f"override key {key!r} needs a section: env., network., ppo., train.")
        section, field = key.split(".", 1)
        if section == "env":
            if field not in env_hints:
                raise _unknown(key, field, env_hints, "EnvConfig")
            env[field] = _coerce(text, env_hints[field], key)
            continue
        if section not in sections:
            raise ConfigError(
                f"unknown config section {section!r} in {key!r}; sections: env, "
                + ", ".join(sorted(sections))
            )
        sub = getattr(cfg, section)
        hints = typing.get_type_hints(type(sub))
        if field not in hints:
            raise _unknown(key, field, [f.name for f in dataclasses.fields(sub)], section)
        changes.setdefault(section, {})[field] = _coerce(text, hints[field], key)
    new = {s: dataclasses.replace(getattr(cfg, s), **c) for s, c in changes.items()}
    out = dataclasses.replace(cfg, env=env, **new)
    validate(out)
    return out
