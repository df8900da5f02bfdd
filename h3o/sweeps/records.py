"""Finished runs kept beside the docs, so a sweep outlives its run folders.

Run folders (``runs/``) are not in the repository and do not survive a move to another machine. With
``--publish`` the sweep command also writes one record per finished run, ``docs/results/<sweep>/<run>.json``:
the run's training config, its results (``results.json``) and the precision and machine it trained on.
A later sweep that finds no folder for a run reuses its record when the config is the same and this
machine trains in the same precision, and reports where the result came from; any other record is
ignored and the run trains again (its new record replaces the old one at the next ``--publish``).
Configs decide what a run is: without a record of its own, a run also reuses the record of another
sweep (``docs/results/*/``) with the same config, seed and precision, and ``--publish`` then keeps a
copy under this sweep's name that names the record it came from (``copied_from``).
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from h3o.config.schema import Config
from h3o.core.io import atomic_write_text
from h3o.core.structured import MISSING, added_keys, config_differences, schema_defaults

NOT_TRAINING_KEYS = ("name", "out_dir", "data.num_workers", "data.cache_mib", "model.renderer.geometry_cache",
                     "trainer.progress_bar", "trainer.by_precision", "trainer.compile", "trainer.compile_backend")
"""Where a run's files go and how its data is fed, not what it trains: never compared (with every key under
them). ``trainer.by_precision`` is merged into the trainer keys when a config is loaded, so those keys
carry its effect."""


def records_dir(repo: Path, sweep_name: str) -> Path:
    """The folder of a sweep's records, ``repo/docs/results/<sweep_name>``."""
    return Path(repo) / "docs" / "results" / sweep_name


def config_stale(stored: dict, cfg: DictConfig | dict) -> list[str]:
    """Dotted keys whose value in the ``stored`` config differs from ``cfg`` (a config, or its plain resolved
    dict). A key the stored config lacks was added to the schema since, so the stored run had its default:
    it counts only where ``cfg`` sets another value. ``NOT_TRAINING_KEYS`` are not counted."""
    planned = cfg if isinstance(cfg, dict) else OmegaConf.to_container(cfg, resolve=True)
    keys = [key for key, _, now in config_differences(stored, planned) if now is not MISSING]
    keys += [key for key, _, _ in added_keys(stored, planned, _schema_defaults())]
    return [key for key in keys if not any(key == k or key.startswith(k + ".") for k in NOT_TRAINING_KEYS)]


@functools.cache
def _schema_defaults() -> dict:
    """The config schema's defaults as a plain dict (``h3o.config.schema.Config``)."""
    return schema_defaults(Config)


def make_record(variant: str, seed: int, config: dict, results: dict, copied_from: str | None = None) -> dict:
    """A record of one finished run (``results`` as ``results.json`` holds them); ``copied_from``: the record
    of another sweep it repeats (a path relative to the repository)."""
    device = results.get("device") or {}
    rec = {"variant": variant, "seed": int(seed), "precision": device.get("precision"), "machine": device.get("name"),
           "code_version": results.get("code_version"), "config": config, "results": results}
    if copied_from:
        rec["copied_from"] = copied_from
    return rec


def write_records(runs, sweep_name: str, repo: Path) -> list[Path]:
    """Write the record of every finished run of ``runs`` (``h3o.sweeps.plan.Run`` with results) whose folder holds
    its ``config.yaml``, and a copy of every record of another sweep a run reused (``Run.record``) under this
    sweep's name; a run reused from this sweep's own record keeps it. Returns the files written."""
    written = []
    own = records_dir(repo, sweep_name)
    for run in runs:
        path = own / f"{Path(run.run_dir).name}.json"
        cfg_file = Path(run.run_dir) / "config.yaml"
        if run.results and cfg_file.is_file():
            done = _write_record(path, run.variant, run.seed, OmegaConf.load(cfg_file), run.results)
        elif run.results and run.record is not None and Path(run.record).resolve().parent != own.resolve():
            source = json.loads(Path(run.record).read_text())
            copied_from = Path(run.record).resolve().relative_to(Path(repo).resolve()).as_posix()
            done = _write_record(path, run.variant, run.seed, OmegaConf.create(source["config"]), source["results"], copied_from)
        else:
            continue
        if done:
            written.append(path)
    return written


def _write_record(path: Path, variant: str, seed: int | None, config, results: dict, copied_from: str | None = None) -> bool:
    """Write the record of a run with ``config`` (an OmegaConf config; ``seed`` None: its ``seed``) and
    ``results`` to ``path`` unless it already holds it; whether it wrote."""
    config = OmegaConf.to_container(config, resolve=True)
    seed = int(config.get("seed", 0)) if seed is None else seed
    text = json.dumps(make_record(variant, seed, config, results, copied_from), indent=1, sort_keys=True) + "\n"
    if path.is_file() and path.read_text() == text:
        return False
    atomic_write_text(path, text)
    return True


def find_record(path: Path, cfg: DictConfig, precision: str) -> tuple[dict | None, str]:
    """The results of the record at ``path`` if it is one of the run ``cfg`` describes trained in ``precision``
    (what ``trainer.precision`` resolves to here), else None; and a note saying why it was not used
    ('' when there is no record)."""
    if not path.is_file():
        return None, ""
    try:
        record = json.loads(path.read_text())
        config, results = record["config"], record["results"]
    except (json.JSONDecodeError, OSError, KeyError, TypeError) as e:
        return None, f"record {path} unreadable ({type(e).__name__}), trained again"
    stale = config_stale(config, cfg)
    if stale:
        return None, f"record {path} has another config ({', '.join(stale[:5])}), trained again"
    if record.get("precision") != precision:
        return None, f"record {path} trained in {record.get('precision')}, this machine trains in {precision}: trained again"
    return results, ""


def find_any_record(records: Path, run_name: str, cfg: DictConfig, precision: str) -> tuple[dict | None, Path | None, str]:
    """(results, the record's path, a note) of the run ``cfg`` describes: its own record
    ``records/<run_name>.json`` (``find_record``) or, without one that fits, the first record of another
    sweep under ``records.parent`` (sorted paths) with the same config, seed and precision. (None, None,
    why the own record was not used) when neither is there; files that are not run records are passed over."""
    own = Path(records) / f"{run_name}.json"
    results, why = find_record(own, cfg, precision)
    if results is not None:
        return results, own, ""
    planned = OmegaConf.to_container(cfg, resolve=True)
    for path in sorted(Path(records).parent.glob("*/*.json")):
        if path.parent.resolve() == Path(records).resolve():
            continue
        try:
            record = json.loads(path.read_text())
            if record.get("seed") != planned.get("seed") or record.get("precision") != precision:
                continue
            stored, found = record["config"], record["results"]
        except (json.JSONDecodeError, OSError, KeyError, TypeError, AttributeError):
            continue
        if isinstance(stored, dict) and isinstance(found, dict) and not config_stale(stored, planned):  # planned: converted once
            return found, path, why
    return None, None, why


def run_record_path(repo: Path, name: str) -> Path:
    """Where the record of the single run ``name`` (not part of a sweep) is kept: ``repo/docs/results/runs/<name>.json``."""
    return Path(repo) / "docs" / "results" / "runs" / f"{name}.json"


def write_run_record(run_dir: Path, repo: Path) -> Path:
    """Write the record of the finished run in ``run_dir`` (its ``config.yaml`` and ``results.json``) to
    ``run_record_path(repo, <folder name>)``; returns the file. Raises FileNotFoundError naming the file a
    run folder lacks, ValueError for a results file that does not parse."""
    run_dir = Path(run_dir)
    cfg_file, res_file = run_dir / "config.yaml", run_dir / "results.json"
    for f in (cfg_file, res_file):
        if not f.is_file():
            raise FileNotFoundError(f"{f}: no such file (is {run_dir} a finished run's folder?)")
    try:
        results = json.loads(res_file.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{res_file}: not JSON ({e})") from e
    path = run_record_path(repo, run_dir.name)
    _write_record(path, run_dir.name, None, OmegaConf.load(cfg_file), results)
    return path

