"""Loading a config: the schema, YAML files and ``key=value`` overrides merged, then every type and value checked."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from h3o.config.schema import Config
from h3o.core.hardware import choose_precision, describe_machine
from h3o.core.structured import ConfigError, check_values, describe_config_error


def load_config(conf_files: list[str] | None = None, overrides: list[str] | None = None,
                auto_precision: str | None = None) -> DictConfig:
    """Merge the schema, YAML files (in order) and ``key=value`` overrides; validate types and keys.

    ``auto_precision``: the precision ``trainer.precision: auto`` stands for when the files'
    ``trainer.by_precision`` recipe is chosen (None: what this machine resolves it to), e.g. to plan the
    run another machine trained; the loaded config keeps ``auto``.

    Raises:
        ConfigError naming the offending file, key or value.
    """
    cfg = OmegaConf.structured(Config)
    for f in conf_files or []:
        p = Path(f)
        if not p.is_file():
            raise ConfigError(f"config file {f} does not exist")
        try:
            loaded = OmegaConf.load(p)
        except Exception as e:  # yaml errors
            raise ConfigError(f"config file {f}: cannot parse ({e})") from e
        try:
            cfg = OmegaConf.merge(cfg, loaded)
        except OmegaConfBaseException as e:
            raise ConfigError(f"config file {f}: {describe_config_error(e)}") from e
    bad = [o for o in overrides or [] if "=" not in o]
    if bad:
        raise ConfigError(f"override(s) {bad} are not of the form key=value")
    try:
        dotlist = OmegaConf.from_dotlist(list(overrides or []))
        full = OmegaConf.merge(cfg, dotlist)
        sized = _by_precision(full, auto_precision)
        if sized is not None:  # the files, then the machine's trainer settings, then the overrides
            full = OmegaConf.merge(cfg, {"trainer": sized}, dotlist)
        cfg = full
    except OmegaConfBaseException as e:
        raise ConfigError(f"override: {describe_config_error(e)}") from e
    try:
        obj = OmegaConf.to_object(cfg)  # resolves interpolations and runs every type check
    except OmegaConfBaseException as e:
        raise ConfigError(describe_config_error(e)) from e
    check_values(obj)
    return cfg


def _by_precision(cfg: DictConfig, auto_precision: str | None = None) -> dict | None:
    """The ``trainer.by_precision`` entry of the precision ``auto`` picks on this machine (or of
    ``auto_precision``), if any."""
    tc = cfg.trainer
    if tc.precision != "auto" or not tc.by_precision:
        return None
    chosen = auto_precision or choose_precision(describe_machine(tc.accelerator))
    entry = tc.by_precision.get(chosen)
    return None if entry is None else OmegaConf.to_container(entry)
