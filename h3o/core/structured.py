"""Plain dicts (checkpoint hyper-parameters, stored YAML/JSON) back into typed config dataclasses, their
differences, and the value checks of config dataclasses (``check_values``).

One helper instead of an ``OmegaConf.merge(OmegaConf.structured(Cls), d)`` at every reader, so every
reader fills missing fields with the defaults of today's schema (an older checkpoint still loads) and
reports an unknown key or a wrong type the same way: a ValueError naming where the dict came from and
the key.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields, is_dataclass
from typing import Any, TypeVar, get_args, get_type_hints

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file or override is invalid; the message names the key or file."""


MISSING = object()
"""``config_differences``' value for a key that the newer of the two dicts lacks."""


def describe_config_error(e: OmegaConfBaseException) -> str:
    """First line of an OmegaConf error, with the full key appended when the message lacks it."""
    msg = str(e).strip().splitlines()[0]
    key = getattr(e, "full_key", None)
    return f"{msg} (key: {key})" if key and str(key) not in msg else msg


def config_differences(stored: Any, now: Any, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """``(dotted key, stored value, current value)`` of every leaf of ``stored`` whose value in ``now``
    differs, in ``stored``'s key order (lists and tuples compare by their items).

    Only ``stored``'s keys are visited: a key added to the schema since ``stored`` was written holds
    its default, which is what ``stored`` used. A key ``now`` lacks gives ``MISSING`` as its value.
    """
    if isinstance(stored, Mapping) and isinstance(now, Mapping):
        out = []
        for k in stored:
            out += config_differences(stored[k], now.get(k, MISSING), f"{prefix}.{k}" if prefix else str(k))
        return out
    if isinstance(stored, (list, tuple)) and isinstance(now, (list, tuple)):
        stored, now = list(stored), list(now)
    return [] if stored == now else [(prefix, stored, now)]


class OptionalSection(dict):
    """The defaults of a config section whose own default is None (an ``Optional[<dataclass>]`` field,
    off unless given): the defaults its keys take once it is given (``schema_defaults``)."""


def schema_defaults(cls: type) -> dict:
    """The defaults of the config dataclass ``cls`` as a plain dict (as ``OmegaConf.structured`` resolves
    them), where every ``Optional[<dataclass>]`` field defaulting to None holds an ``OptionalSection`` of
    that dataclass's defaults instead, so the default of a key inside a section that is off by default is
    known too (``added_keys``)."""
    return _fill_sections(OmegaConf.to_container(OmegaConf.structured(cls), resolve=True), cls)


def _fill_sections(values: dict, cls: type) -> dict:
    hints = get_type_hints(cls)
    for f in fields(cls):
        inner = _dataclass_of(hints.get(f.name))
        if inner is None:
            continue
        if values.get(f.name) is None:
            values[f.name] = OptionalSection(schema_defaults(inner))
        elif isinstance(values[f.name], Mapping):
            _fill_sections(values[f.name], inner)
    return values


def _dataclass_of(tp) -> type | None:
    """The dataclass a field's type ``tp`` names (``X`` or ``Optional[X]``), else None."""
    if isinstance(tp, type) and is_dataclass(tp):
        return tp
    args = [a for a in get_args(tp) if a is not type(None)]
    return args[0] if len(args) == 1 and isinstance(args[0], type) and is_dataclass(args[0]) else None


def added_keys(stored: Any, now: Any, defaults: Any, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """``(dotted key, current value, schema default)`` of every leaf of ``now`` under a key that ``stored``
    lacks (added to the schema since ``stored`` was written, so ``stored`` ran with its default), where
    the current value is not that default (``MISSING`` when ``defaults`` lacks the key too)."""
    if not (isinstance(stored, Mapping) and isinstance(now, Mapping)):
        return []
    out = []
    for k, v in now.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        d = defaults.get(k, MISSING) if isinstance(defaults, Mapping) else MISSING
        if k in stored:
            out += added_keys(stored[k], v, d, key)
        else:
            out += _leaves_off_default(v, d, key)
    return out


def _leaves_off_default(now: Any, default: Any, prefix: str) -> list[tuple[str, Any, Any]]:
    if isinstance(default, OptionalSection):  # a section off by default: given and on is off its default
        off = now is None or (isinstance(now, Mapping) and now.get("enabled") is False)
        return [] if off else [(prefix, now, None)]
    if isinstance(now, Mapping) and isinstance(default, Mapping):
        return [x for k, v in now.items() for x in _leaves_off_default(v, default.get(k, MISSING), f"{prefix}.{k}")]
    if isinstance(now, (list, tuple)) and isinstance(default, (list, tuple)):
        now, default = list(now), list(default)
    return [] if now == default else [(prefix, now, default)]


def dataclass_from_dict(cls: type[T], data: Any, what: str) -> T:
    """An instance of the dataclass ``cls`` from ``data`` (a dict, DictConfig or None = all defaults).

    Fields missing from ``data`` keep ``cls``'s defaults; nested dataclasses are rebuilt too.

    Raises:
        ValueError: ``"<what>: <reason> (key: <key>)"`` for an unknown key, a wrong type or a non-dict.
    """
    if data is not None and not isinstance(data, (Mapping, DictConfig)):
        raise ValueError(f"{what}: expected a mapping of {cls.__name__} fields, got {type(data).__name__}")
    try:
        return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(cls), data or {}))  # type: ignore[return-value]
    except OmegaConfBaseException as e:
        raise ValueError(f"{what}: {describe_config_error(e)}") from e


def check_values(obj, key: str = "") -> None:
    """Run the ``check()`` of every config dataclass in ``obj`` (ranges, enumerations, grid consistency).

    Each ``check()`` sits next to its dataclass and raises ValueError starting with the field name;
    this prefixes the full key, so the user reads e.g. ``model.renderer.step_ratio must be > 0``.
    Run by ``h3o.config.load.load_config`` and by constructors given a config directly (``H3OModule``).
    """
    if not is_dataclass(obj):
        return
    if hasattr(obj, "check"):
        try:
            obj.check()
        except ValueError as e:
            raise ConfigError(f"{key}.{e}" if key else str(e)) from None
    for f in fields(obj):
        check_values(getattr(obj, f.name), f"{key}.{f.name}" if key else f.name)
