"""Plain dicts (checkpoint hyper-parameters, stored YAML/JSON) back into typed config dataclasses.

One helper instead of an ``OmegaConf.merge(OmegaConf.structured(Cls), d)`` at every reader, so every
reader fills missing fields with the defaults of today's schema (an older checkpoint still loads) and
reports an unknown key or a wrong type the same way: a ValueError naming where the dict came from and
the key.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, TypeVar

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

T = TypeVar("T")


def describe_config_error(e: OmegaConfBaseException) -> str:
    """First line of an OmegaConf error, with the full key appended when the message lacks it."""
    msg = str(e).strip().splitlines()[0]
    key = getattr(e, "full_key", None)
    return f"{msg} (key: {key})" if key and str(key) not in msg else msg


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
