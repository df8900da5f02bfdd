"""A sweep file parsed and planned: ``Sweep`` (base configs, common overrides, named variants, seeds), its
validation (``SweepError`` names the key), and the (variant, seed) ``Run`` list with each run's folder."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from h3o.config.load import load_config
from h3o.core.structured import ConfigError
from h3o.sweeps.cluster import EXECUTORS, SubmititConfig, parse_submitit

SWEEP_KEYS = {"name", "description", "base", "overrides", "seeds", "out_dir", "variants", "findings", "plot", "executor", "submitit"}


VARIANT_KEYS = {"conf", "overrides"}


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
    findings: list["Finding"] = field(default_factory=list)
    """Paired comparisons of its variants that ``--publish`` writes into the docs (``h3o.sweeps.findings``)."""
    plot: bool = False
    """Whether ``--publish`` also draws ``docs/img/<name>.png``: mIoU and RayIoU of every variant, mean ± std
    over its finished seeds (``h3o.viz.curves.bars``)."""
    executor: str = "local"
    """How the runs train: 'local' (here, one after another) or 'submitit' (cluster jobs, ``h3o.sweeps.cluster``)."""
    submitit: SubmititConfig = field(default_factory=SubmititConfig)
    """The jobs' cluster settings, for ``executor: submitit``."""


FINDING_KINDS = ("gain", "share")
FINDING_METRICS = {"miou": "mIoU", "rayiou": "RayIoU", "fscore": "F-score", "precision": "precision", "recall": "recall",
                   "miou_shared": "mIoU over shared classes"}
"""The scores a finding may compare, besides ``iou_<class>`` (a class's IoU), and their titles: results.json's
own, and ``miou_shared``, each run's mean IoU over the classes whose IoU both runs of the pair define
(``h3o.sweeps.findings.shared_mious``): a class one run leaves out of its mIoU (no voxel of it predicted nor in
the ground truth) then does not move the comparison."""


@dataclass
class Finding:
    """One paired comparison of two variants, seed by seed (the same seed: the same kept scenes and
    initial weights). ``gain``: ``a - b`` in points of ``metric``; ``share``: ``100 a / b`` percent."""

    kind: str
    """'gain' or 'share'."""
    a: str
    """The variant compared."""
    b: str
    """The variant it is compared against."""
    label: str
    """What the line says it measures."""
    metric: str = "miou"
    """The score compared (percent): one of ``FINDING_METRICS``, or 'iou_<class>' (that class's IoU)."""
    target: float | None = None
    """Met when the mean over seeds is at least this (points for 'gain', percent for 'share')."""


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
    record: Path | None = None
    """The published record its results came from, when it did not train here (``h3o.sweeps.records``)."""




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
    findings = _findings(data.get("findings"), {v.name for v in variants})
    plot = data.get("plot", False)
    if not isinstance(plot, bool):
        raise SweepError(f"plot: expected true or false, got {plot!r}")
    executor = data.get("executor", "local")
    if executor not in EXECUTORS:
        raise SweepError(f"executor: expected one of {list(EXECUTORS)}, got {executor!r}")
    try:
        submitit = parse_submitit(data.get("submitit"))
    except ValueError as e:
        raise SweepError(str(e)) from None
    return Sweep(
        name=name,
        base=_str_list(data.get("base"), "base"),
        overrides=_str_list(data.get("overrides"), "overrides"),
        seeds=list(seeds),
        out_dir=str(data.get("out_dir") or f"runs/sweeps/{name}"),
        variants=variants,
        description=str(data.get("description") or ""),
        findings=findings,
        plot=plot,
        executor=executor,
        submitit=submitit,
    )


def _findings(raw, variant_names: set[str]) -> list[Finding]:
    """The ``findings:`` list of a sweep file: items ``{gain: A, over: B, label: ..., [metric], [target]}``
    or ``{share: A, of: B, ...}``; every variant named must be one of the file's."""
    if raw is None:
        return []
    if not isinstance(raw, list):
        raise SweepError(f"findings: expected a list of comparisons, got {type(raw).__name__}")
    out = []
    for i, item in enumerate(raw):
        where = f"findings[{i}]"
        if not isinstance(item, dict):
            raise SweepError(f"{where}: expected a mapping such as {{gain: A, over: B, label: ...}}")
        kinds = [k for k in FINDING_KINDS if k in item]
        if len(kinds) != 1:
            raise SweepError(f"{where}: name exactly one of {list(FINDING_KINDS)}, got keys {sorted(item)}")
        kind = kinds[0]
        other = "over" if kind == "gain" else "of"
        allowed = {kind, other, "label", "metric", "target"}
        bad = set(item) - allowed
        if bad:
            raise SweepError(f"{where}: unknown key(s) {sorted(bad)}; expected {sorted(allowed)}")
        if other not in item or "label" not in item:
            raise SweepError(f"{where}: a '{kind}' needs '{other}' (the variant it is compared against) and 'label'")
        for key in (kind, other):
            if str(item[key]) not in variant_names:
                raise SweepError(f"{where}.{key}: '{item[key]}' is not a variant of this sweep")
        metric = str(item.get("metric", "miou"))
        if metric not in FINDING_METRICS and not (metric.startswith("iou_") and len(metric) > 4):
            raise SweepError(f"{where}.metric: '{metric}' is not one of {list(FINDING_METRICS)} or iou_<class>")
        target = item.get("target")
        if target is not None and (isinstance(target, bool) or not isinstance(target, (int, float))):
            raise SweepError(f"{where}.target: expected a number, got {target!r}")
        out.append(Finding(kind, str(item[kind]), str(item[other]), str(item["label"]), metric,
                           None if target is None else float(target)))
    return out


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


def run_name(variant: str, seed: int) -> str:
    """The name of a sweep run: its folder under ``<out_dir>/runs`` and its record ``<name>.json``."""
    return f"{variant}-seed{seed}"


def plan_runs(sweep: Sweep, out_dir: str | Path | None = None, auto_precision: str | None = None) -> list[Run]:
    """Every (variant, seed) run with its validated config, in seed-major order (every variant at
    the first seed, then at the next, ...): a sweep stopped part-way has compared every variant at
    the same seeds. ``auto_precision``: the precision ``trainer.precision: auto`` stands for
    (``load_config``; None: this machine's), to plan the runs of a machine of another CPU kind.

    Every config is loaded before any run starts; all problems are reported together.

    Raises:
        SweepError naming each failing variant and its key or file.
    """
    out = Path(out_dir or sweep.out_dir)
    runs, problems = [], []
    for v in sweep.variants:
        for seed in sweep.seeds:
            name = run_name(v.name, seed)
            extra = [f"out_dir={out / 'runs'}", f"name={name}", f"seed={seed}"]
            try:
                cfg = load_config(sweep.base + v.conf, sweep.overrides + v.overrides + extra, auto_precision)
            except ConfigError as e:
                problems.append(f"variant '{v.name}': {e}")
                break  # the other seeds of this variant fail the same way
            runs.append(Run(v.name, seed, out / "runs" / name, cfg))
    if problems:
        raise SweepError("invalid sweep, no run started:\n  " + "\n  ".join(problems))
    return sorted(runs, key=lambda r: sweep.seeds.index(r.seed))  # stable: variants keep their order


@dataclass(frozen=True)
class Shard:
    """The ``index``-th (1-based) of ``count`` disjoint parts of a sweep's run list (``--shard K/N``)."""

    index: int
    """K, from 1 to ``count``."""
    count: int
    """N, the number of parts (machines) the runs are shared among."""

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"


def parse_shard(text: str) -> Shard:
    """``"K/N"`` as a ``Shard``. Raises SweepError unless K and N are integers with 1 <= K <= N."""
    parts = str(text).strip().split("/")
    try:
        index, count = (int(p) for p in parts)
    except ValueError:
        raise SweepError(f"--shard: expected K/N with integers K and N (e.g. 1/4), got {text!r}") from None
    if count < 1 or not 1 <= index <= count:
        raise SweepError(f"--shard {text}: expected 1 <= K <= N (part K of N), got K={index}, N={count}")
    return Shard(index, count)


def in_shard(position: int, shard: Shard | None) -> bool:
    """Whether the run at ``position`` (0-based) of the planned, seed-major run list belongs to ``shard``
    (every run does when ``shard`` is None). The runs are dealt out in turn: run i to part ``i mod N + 1``, so
    each part keeps the seed-major order and all parts work through the first seed before the next."""
    return shard is None or position % shard.count == shard.index - 1


def shard_runs(runs: list[Run], shard: Shard | None) -> list[Run]:
    """The runs of ``runs`` (``plan_runs``' list) that ``shard`` trains, in their order."""
    return [r for i, r in enumerate(runs) if in_shard(i, shard)]


