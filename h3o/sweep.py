"""``python -m h3o.sweep conf/sweeps/NAME.yaml [--dry-run] [--out DIR] [--seeds S ...] [--set k=v]``: ablation sweeps.

A sweep file (docs/SWEEPS.md) names base config files, named variants (extra config files and/or
``key=value`` overrides) and seeds. Every (variant, seed) run goes through ``h3o.training.fit`` with
``out_dir=<out>/runs`` and ``name=<variant>-seed<k>``; a run whose folder already holds
``results.json`` is skipped, one with ``checkpoints/last.ckpt`` but no results is resumed. Every
variant's config is validated before the first run starts. A run that crashes is recorded as failed
(with its error) and the sweep goes on. ``<out>/results.md`` and ``<out>/results.csv`` hold mean ± std
over seeds per variant; ``<out>/runs.csv`` one row per run.

By default each run trains in a fresh child process, so that its peak memory is its own (a process'
peak RSS never goes down) and a hard crash (out of memory, a segfault) only fails that run.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import multiprocessing as mp
import sys
import traceback
from dataclasses import dataclass, field, replace
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from h3o.config import Config, ConfigError, load_config
from h3o.data.classes import OCC3D_CLASSES
from h3o.data.io import atomic_write_text
from h3o.runs import code_version
from h3o.structured import MISSING, config_differences
from h3o.training import fit

SWEEP_KEYS = {"name", "description", "base", "overrides", "seeds", "out_dir", "variants"}
VARIANT_KEYS = {"conf", "overrides"}
SUMMARY_METRICS = [  # (results.json key, column title); then the heads' reconstruction scores (``_metric_keys``)
    ("miou", "mIoU"),
    ("fscore", "F-score"),
    ("precision", "precision"),
    ("recall", "recall"),
    ("rayiou", "RayIoU"),
    ("train_time_s", "train time (s)"),
    ("skipped_steps", "skipped steps"),
    ("train_3d_labelled", "3D-labelled samples"),
    ("peak_mem_mib", "peak mem (MiB)"),
    ("baseline_miou", "baseline mIoU"),
]
SUMMARY_TITLES = dict(SUMMARY_METRICS)


class SweepError(ValueError):
    """A sweep file is invalid; the message names the variant and the key or file."""


@dataclass
class Variant:
    """One named setting of a sweep."""

    name: str
    """Variant name (a run folder name prefix, so letters, digits, ``_``, ``-``, ``.``)."""
    conf: list[str] = field(default_factory=list)
    """Config files applied after the sweep's base files."""
    overrides: list[str] = field(default_factory=list)
    """``key=value`` overrides applied after the sweep's common overrides."""


@dataclass
class Sweep:
    """A parsed sweep file."""

    name: str
    """Sweep name (default: the file's stem)."""
    base: list[str]
    """Base config files of every run."""
    overrides: list[str]
    """``key=value`` overrides of every run (before each variant's own)."""
    seeds: list[int]
    """Seeds; each variant runs once per seed."""
    out_dir: str
    """Sweep folder: ``runs/`` (run folders), ``results.md``, ``results.csv``, ``runs.csv``."""
    variants: list[Variant]
    """The variants, in file order."""
    description: str = ""
    """Free text, copied into results.md."""


@dataclass
class Run:
    """One (variant, seed) run and what became of it."""

    variant: str
    seed: int
    run_dir: Path
    cfg: DictConfig
    status: str = "pending"
    """'pending', 'done' (trained now), 'skipped' (finished earlier), 'failed'."""
    error: str = ""
    """Why it failed; for a skipped run trained on other code, that note (``other_code``)."""
    results: dict | None = None


# -------------------------------------------------------------------------------------- sweep files


def _str_list(value, where: str) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, (str, int, float, bool)) for v in value):
        raise SweepError(f"{where}: expected a list of strings, got {value!r}")
    return [str(v) for v in value]


def parse_sweep(data: dict, default_name: str = "sweep", base_dir: Path | None = None) -> Sweep:
    """A Sweep from the plain dict of a sweep file (validates its structure, not the run configs).

    Relative config paths are taken as they are (relative to the working directory, like h3o.fit's).
    """
    if not isinstance(data, dict):
        raise SweepError(f"a sweep file must be a mapping, got {type(data).__name__}")
    unknown = set(data) - SWEEP_KEYS
    if unknown:
        raise SweepError(f"unknown sweep key(s) {sorted(unknown)}; expected {sorted(SWEEP_KEYS)}")
    seeds = data.get("seeds", [0])
    if isinstance(seeds, int):
        seeds = [seeds]
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise SweepError(f"seeds: expected a non-empty list of integers, got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise SweepError(f"seeds: {seeds} repeats a seed")
    raw_variants = data.get("variants")
    if not isinstance(raw_variants, dict) or not raw_variants:
        raise SweepError("variants: expected a non-empty mapping name -> {conf: [...], overrides: [...]}")
    variants = []
    for vname, v in raw_variants.items():
        vname = str(vname)
        if not vname or any(not (c.isalnum() or c in "_-.") for c in vname):
            raise SweepError(f"variant '{vname}': a name may hold only letters, digits, '_', '-' and '.'")
        if v is None or isinstance(v, list):  # shorthand: a plain list of overrides
            v = {"overrides": v or []}
        if not isinstance(v, dict):
            raise SweepError(f"variant '{vname}': expected a mapping with conf/overrides or a list of overrides")
        bad = set(v) - VARIANT_KEYS
        if bad:
            raise SweepError(f"variant '{vname}': unknown key(s) {sorted(bad)}; expected {sorted(VARIANT_KEYS)}")
        variants.append(Variant(vname, _str_list(v.get("conf"), f"variant '{vname}': conf"),
                                _str_list(v.get("overrides"), f"variant '{vname}': overrides")))
    name = str(data.get("name") or default_name)
    return Sweep(
        name=name,
        base=_str_list(data.get("base"), "base"),
        overrides=_str_list(data.get("overrides"), "overrides"),
        seeds=list(seeds),
        out_dir=str(data.get("out_dir") or f"runs/sweeps/{name}"),
        variants=variants,
        description=str(data.get("description") or ""),
    )


def load_sweep(path: str | Path) -> Sweep:
    """Read and parse a sweep YAML file."""
    p = Path(path)
    if not p.is_file():
        raise SweepError(f"sweep file {p} does not exist")
    try:
        data = OmegaConf.to_container(OmegaConf.load(p), resolve=True)
    except Exception as e:
        raise SweepError(f"sweep file {p}: cannot parse ({e})") from e
    return parse_sweep(data, default_name=p.stem)


def plan_runs(sweep: Sweep, out_dir: str | Path | None = None) -> list[Run]:
    """Every (variant, seed) run with its validated config, in seed-major order (every variant at
    the first seed, then at the next, ...): a sweep stopped part-way has compared every variant at
    the same seeds.

    Every config is loaded before any run starts; all problems are reported together.

    Raises:
        SweepError naming each failing variant and its key or file.
    """
    out = Path(out_dir or sweep.out_dir)
    runs, problems = [], []
    for v in sweep.variants:
        for seed in sweep.seeds:
            name = f"{v.name}-seed{seed}"
            extra = [f"out_dir={out / 'runs'}", f"name={name}", f"seed={seed}"]
            try:
                cfg = load_config(sweep.base + v.conf, sweep.overrides + v.overrides + extra)
            except ConfigError as e:
                problems.append(f"variant '{v.name}': {e}")
                break  # the other seeds of this variant fail the same way
            runs.append(Run(v.name, seed, out / "runs" / name, cfg))
    if problems:
        raise SweepError("invalid sweep, no run started:\n  " + "\n  ".join(problems))
    return sorted(runs, key=lambda r: sweep.seeds.index(r.seed))  # stable: variants keep their order


# ------------------------------------------------------------------------------------------ running


def read_results(run_dir: Path) -> dict | None:
    p = run_dir / "results.json"
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except (json.JSONDecodeError, OSError):
        return None


# where a run's files go, not what it trains: a finished run folder copied from another sweep (the
# same variant at the same seed under another name) counts as done
RUN_PLACE_KEYS = ("name", "out_dir")


def stale_keys(run_dir: Path, cfg: DictConfig) -> list[str]:
    """Dotted keys whose value in ``run_dir/config.yaml`` differs from ``cfg`` (keys that the stored
    config lacks, added to the schema since, and ``RUN_PLACE_KEYS`` are not counted)."""
    p = run_dir / "config.yaml"
    if not p.is_file():
        return []
    stored = OmegaConf.to_container(OmegaConf.load(p), resolve=True)
    planned = OmegaConf.to_container(cfg, resolve=True)
    return [key for key, _, now in config_differences(stored, planned)
            if now is not MISSING and key not in RUN_PLACE_KEYS]


def other_code(results: dict) -> str:
    """'' when a finished run's ``results.json`` was written by the code installed now, else a note
    naming both versions (``h3o.runs.code_version``; 'unknown' for results older than that key)."""
    stored = results.get("code_version")
    if stored == code_version():
        return ""
    return f"trained on code {stored or 'unknown'}, now {code_version()}"


def _child(cfg_yaml: str, resume: bool, error_file: str) -> None:
    """Child-process entry: one fit; a failure leaves its message in ``error_file``."""
    try:
        fit(OmegaConf.merge(OmegaConf.structured(Config), OmegaConf.create(cfg_yaml)), resume=resume, evaluate=True)
    except BaseException as e:  # SystemExit from fit's checks included
        Path(error_file).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(Path(error_file), _describe_error(e) + "\n\n" + traceback.format_exc())
        sys.exit(1)


def _describe_error(e: BaseException) -> str:
    msg = str(e).strip().splitlines()
    return f"{type(e).__name__}: {msg[-1] if msg else ''}"[:300]


def execute_run(run: Run, isolate: bool = True) -> Run:
    """Run (or resume, or skip) one run; sets ``status``, ``error`` and ``results``. Never raises
    for a failing run (KeyboardInterrupt still stops the sweep)."""
    done = read_results(run.run_dir)
    if done is not None:
        stale = stale_keys(run.run_dir, run.cfg)
        if stale:  # never reuse a result trained with other settings under this run's name
            run.status = "failed"
            run.error = (f"{run.run_dir} finished with another config ({', '.join(stale[:5])}); "
                         f"delete that folder or choose another --out")
            return run
        run.status, run.results = "skipped", done
        # reused all the same (configs decide what a run is): a fix that changes results needs the
        # folder moved aside, which this note prompts
        run.error = other_code(done)
        return run
    resume = (run.run_dir / "checkpoints" / "last.ckpt").is_file()
    error_file = run.run_dir / "sweep_error.txt"
    error_file.unlink(missing_ok=True)
    if isolate:
        proc = mp.get_context("spawn").Process(target=_child, args=(OmegaConf.to_yaml(run.cfg), resume, str(error_file)))
        proc.start()
        try:
            proc.join()
        except KeyboardInterrupt:
            proc.terminate()
            proc.join()
            raise
        code = proc.exitcode
        error = error_file.read_text().split("\n\n")[0] if error_file.is_file() else (
            f"child process killed by signal {-code}" if code and code < 0 else f"child process exited with {code}" if code else "")
    else:
        error = ""
        try:
            fit(run.cfg, resume=resume, evaluate=True)
        except KeyboardInterrupt:
            raise
        except BaseException as e:
            error = _describe_error(e)
            run.run_dir.mkdir(parents=True, exist_ok=True)
            atomic_write_text(error_file, error + "\n\n" + traceback.format_exc())
    run.results = read_results(run.run_dir)
    if run.results is None:
        run.status, run.error = "failed", error or "no results.json was written"
    else:
        run.status = "done"
    return run


def run_sweep(sweep: Sweep, out_dir: str | Path | None = None, isolate: bool = True, log=print) -> list[Run]:
    """Validate every run, then execute them in order, rewriting the tables after each run."""
    out = Path(out_dir or sweep.out_dir)
    runs = plan_runs(sweep, out)
    out.mkdir(parents=True, exist_ok=True)
    for i, run in enumerate(runs):
        log(f"[sweep {sweep.name}] run {i + 1}/{len(runs)}: {run.variant} seed {run.seed} -> {run.run_dir}")
        execute_run(run, isolate=isolate)
        log(f"[sweep {sweep.name}] {run.variant} seed {run.seed}: {run.status}" + (f" ({run.error})" if run.error else ""))
        write_tables(sweep, runs, out)
    return runs


# ------------------------------------------------------------------------------------------- tables


def mean_std(values) -> tuple[float, float, int]:
    """(mean, sample std (ddof 1; NaN for one value), count) of the finite values; (NaN, NaN, 0) if none."""
    xs = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not xs:
        return math.nan, math.nan, 0
    m = sum(xs) / len(xs)
    if len(xs) == 1:
        return m, math.nan, 1
    return m, math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1)), len(xs)


def _flat_metrics(results: dict) -> dict[str, float]:
    """The summary numbers of one results.json (percent, seconds, MiB)."""
    out = {k: results.get(k) for k, _ in SUMMARY_METRICS if k in results}
    if results.get("peak_mem_bytes") is not None:
        out["peak_mem_mib"] = results["peak_mem_bytes"] / 2**20
    if isinstance(results.get("baseline"), dict):
        out["baseline_miou"] = results["baseline"].get("miou")
    if isinstance(results.get("train_samples"), dict):
        out["train_3d_labelled"] = results["train_samples"].get("with_3d_labels")
    # the rendered maps' scores: whatever keys the enabled heads' score_results gave (results.json
    # "reconstruction"), a column each, titled by its key
    rec = results.get("reconstruction") or {}
    out.update({k: v for k, v in rec.items() if k not in SUMMARY_TITLES and (v is None or isinstance(v, (int, float)))})
    return {k: (math.nan if v is None else float(v)) for k, v in out.items()}


def _metric_keys(dicts) -> list[str]:
    """The summary keys present in any of ``dicts``: ``SUMMARY_METRICS``' in its order, then the
    reconstruction scores in the order they first appear."""
    present = list(dict.fromkeys(k for d in dicts for k in d))
    return [k for k, _ in SUMMARY_METRICS if k in present] + [k for k in present if k not in SUMMARY_TITLES]


def _digits(key: str) -> int:
    """Decimals of a summary column: 1 for seconds and MiB, 3 for the reconstruction scores (AbsRel
    is a fraction near 0.1), 2 for the percentages."""
    return 0 if key in ("skipped_steps", "train_3d_labelled") else 1 if key in ("train_time_s", "peak_mem_mib") else 2 if key in SUMMARY_TITLES else 3


def aggregate(runs: list[Run]) -> list[dict]:
    """Per variant (file order): ``variant``, ``seeds_ok``, ``seeds_total``, ``failed`` [(seed, error)],
    ``metrics`` {key: (mean, std, n)} and ``per_class`` {class: (mean, std, n)} over its finished runs."""
    rows = []
    for vname in dict.fromkeys(r.variant for r in runs):
        mine = [r for r in runs if r.variant == vname]
        ok = [r.results for r in mine if r.results is not None]
        flat = [_flat_metrics(res) for res in ok]
        keys = _metric_keys(flat)
        classes = _class_order(c for res in ok for c in (res.get("per_class_iou") or {}))
        rows.append({
            "variant": vname,
            "seeds_ok": len(ok),
            "seeds_total": len(mine),
            "pending": sum(r.status == "pending" for r in mine),
            "failed": [(r.seed, r.error) for r in mine if r.status == "failed"],
            "metrics": {k: mean_std(f.get(k) for f in flat) for k in keys},
            "per_class": {c: mean_std((res.get("per_class_iou") or {}).get(c) for res in ok) for c in classes},
            "code_versions": sorted({res.get("code_version") or "unknown" for res in ok}),
        })
    return rows


def _class_order(names) -> list[str]:
    """Unique class names, in the Occ3D id order when they are all Occ3D classes (results.json sorts keys)."""
    names = list(dict.fromkeys(names))
    return [c for c in OCC3D_CLASSES if c in names] if set(names) <= set(OCC3D_CLASSES) else names


def fmt_mean_std(ms: tuple[float, float, int], digits: int = 2) -> str:
    m, s, n = ms
    if n == 0:
        return "-"
    return f"{m:.{digits}f}" if n == 1 else f"{m:.{digits}f} ± {s:.{digits}f}"


def markdown_table(sweep: Sweep, rows: list[dict]) -> str:
    """results.md: the summary table, the per-class IoU table (classes x variants) and the failures."""
    lines = [f"# Sweep `{sweep.name}`", ""]
    if sweep.description:
        lines += [sweep.description.strip(), ""]
    lines += [f"Seeds {sweep.seeds}; mean ± sample std over the seeds that finished (percent unless noted).", "",
              "Base config(s): " + ", ".join(f"`{b}`" for b in sweep.base) + "; common overrides: "
              + (" ".join(f"`{o}`" for o in sweep.overrides) or "none") + ".", ""]
    cols = [(k, SUMMARY_TITLES.get(k, k)) for k in _metric_keys(r["metrics"] for r in rows)]
    lines.append("| variant | seeds ok | " + " | ".join(t for _, t in cols) + " |")
    lines.append("|---|---|" + "---|" * len(cols))
    for r in rows:
        cells = [fmt_mean_std(r["metrics"].get(k, (math.nan, math.nan, 0)), _digits(k)) for k, _ in cols]
        pending = f" ({r['pending']} pending)" if r.get("pending") else ""
        lines.append(f"| {r['variant']} | {r['seeds_ok']}/{r['seeds_total']}{pending} | " + " | ".join(cells) + " |")
    classes = _class_order(c for r in rows for c in r["per_class"])
    if classes:
        lines += ["", "Per-class IoU:", "", "| class | " + " | ".join(r["variant"] for r in rows) + " |",
                  "|---|" + "---|" * len(rows)]
        for c in classes:
            lines.append(f"| {c} | " + " | ".join(fmt_mean_std(r["per_class"].get(c, (math.nan, math.nan, 0))) for r in rows) + " |")
    versions = sorted({v for r in rows for v in r.get("code_versions", ())})
    if versions:
        now = code_version()
        lines += ["", "Code versions of the finished runs (`h3o.runs.code_version`): "
                  + ", ".join(f"`{v}`" + (" (now)" if v == now else "") for v in versions)
                  + ("" if versions == [now] else f"; the code now is `{now}`") + "."]
    failures = [(r["variant"], s, e) for r in rows for s, e in r["failed"]]
    if failures:
        lines += ["", "Failed runs:", ""] + [f"- {v} seed {s}: {e.replace('|', '/')}" for v, s, e in failures]
    return "\n".join(lines) + "\n"


def _num(x: float) -> str:
    return "" if x is None or not math.isfinite(x) else f"{x:.6g}"


def csv_table(rows: list[dict]) -> str:
    """results.csv: one row per variant; ``<metric>_mean``, ``<metric>_std`` and ``iou_<class>_mean/std``."""
    keys = _metric_keys(r["metrics"] for r in rows)
    classes = _class_order(c for r in rows for c in r["per_class"])
    head = ["variant", "seeds_ok", "seeds_total"]
    head += [f"{k}_{s}" for k in keys for s in ("mean", "std")]
    head += [f"iou_{c}_{s}" for c in classes for s in ("mean", "std")]
    head += ["failed"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(head)
    nan = (math.nan, math.nan, 0)
    for r in rows:
        row = [r["variant"], r["seeds_ok"], r["seeds_total"]]
        row += [_num(r["metrics"].get(k, nan)[i]) for k in keys for i in (0, 1)]
        row += [_num(r["per_class"].get(c, nan)[i]) for c in classes for i in (0, 1)]
        row += ["; ".join(f"seed {s}: {e}" for s, e in r["failed"])]
        w.writerow(row)
    return buf.getvalue()


def runs_csv(runs: list[Run]) -> str:
    """runs.csv: one row per run (variant, seed, status, error, summary metrics, run folder)."""
    flats = [_flat_metrics(r.results) if r.results else {} for r in runs]
    keys = list(SUMMARY_TITLES) + [k for k in _metric_keys(flats) if k not in SUMMARY_TITLES]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["variant", "seed", "status", "error", *keys, "code_version", "run_dir"])
    for r, flat in zip(runs, flats):
        code = (r.results or {}).get("code_version", "")
        w.writerow([r.variant, r.seed, r.status, r.error, *[_num(flat.get(k, math.nan)) for k in keys], code, str(r.run_dir)])
    return buf.getvalue()


def write_tables(sweep: Sweep, runs: list[Run], out_dir: str | Path) -> None:
    """Write results.md, results.csv and runs.csv under ``out_dir``, each atomically."""
    out = Path(out_dir)
    rows = aggregate(runs)
    atomic_write_text(out / "results.md", markdown_table(sweep, rows))
    atomic_write_text(out / "results.csv", csv_table(rows))
    atomic_write_text(out / "runs.csv", runs_csv(runs))


# ---------------------------------------------------------------------------------------------- CLI


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m h3o.sweep", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sweep", type=Path, help="sweep YAML file (conf/sweeps/*.yaml)")
    p.add_argument("--out", type=Path, help="sweep folder (default: the file's out_dir, else runs/sweeps/<name>)")
    p.add_argument("--dry-run", action="store_true", help="validate every run's config and list the runs; train nothing")
    p.add_argument("--seeds", type=int, nargs="+", help="replace the file's seeds (e.g. a quick one-seed pass)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="extra override of every run, after the file's common ones (repeatable)")
    p.add_argument("--in-process", action="store_true", help="train in this process (peak memory then accumulates over runs)")
    args = p.parse_args(argv)
    try:
        sweep = load_sweep(args.sweep)
        if args.seeds:
            sweep = replace(sweep, seeds=list(dict.fromkeys(args.seeds)))
        sweep = replace(sweep, overrides=sweep.overrides + args.set)
        if args.dry_run:
            runs = plan_runs(sweep, args.out)
            for r in runs:
                done = read_results(r.run_dir)
                state = "finished" if done else "resume" if (r.run_dir / "checkpoints" / "last.ckpt").is_file() else "new"
                note = other_code(done) if done else ""
                note = f"  ({note})" if note else ""
                print(f"{r.variant:<20} seed {r.seed:<4} {state:<9} {r.run_dir}{note}")
            print(f"{len(runs)} runs, all configs valid")
            return 0
        runs = run_sweep(sweep, args.out, isolate=not args.in_process)
    except SweepError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out or sweep.out_dir)
    print(markdown_table(sweep, aggregate(runs)))
    print(f"tables: {out / 'results.md'}, {out / 'results.csv'}, {out / 'runs.csv'}")
    return 1 if any(r.status == "failed" for r in runs) else 0


if __name__ == "__main__":
    sys.exit(main())
