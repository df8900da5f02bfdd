"""Sweep runs as cluster jobs: ``executor: submitit`` hands every run that still has to train to
``submitit.AutoExecutor`` (SLURM on a cluster; ``local`` or ``debug`` on one machine) instead of a child
process here. submitit is an optional dependency (``pip install -e ".[cluster]"``), imported only when this
executor is asked for. The jobs write into the sweep folder, so on a cluster it must lie on a file system
the nodes share; the sweep process waits for the jobs and reads each run's ``results.json`` from there."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

EXECUTORS = ("local", "submitit")
"""How a sweep trains its runs: ``local``, one after another on this machine (``h3o.sweeps.execute``);
``submitit``, as jobs of ``submitit.AutoExecutor`` (``SubmititConfig``)."""

CLUSTER_EXTRA = 'pip install -e ".[cluster]"'


@dataclass
class SubmititConfig:
    """The ``submitit:`` mapping of a sweep file: where and with what each run's job is submitted."""

    cluster: str | None = None
    """submitit's executor: ``slurm``, ``local`` (a process per job on this machine) or ``debug`` (each job in
    this process, when its result is asked for); None: SLURM where ``sbatch`` is found, else ``local``."""
    folder: str | None = None
    """submitit's job files and logs (``%j`` becomes the job id); None: ``<sweep folder>/submitit``."""
    partition: str | None = None
    """SLURM partition (``--partition``); None: the cluster's default."""
    account: str | None = None
    """SLURM account charged (``--account``)."""
    qos: str | None = None
    """SLURM quality of service (``--qos``)."""
    constraint: str | None = None
    """SLURM node feature constraint (``--constraint``, e.g. ``a100``)."""
    nodes: int = 1
    """Nodes per run."""
    gpus_per_node: int = 1
    """GPUs per node; 0 for CPU jobs."""
    tasks_per_node: int = 1
    """Tasks (processes) per node; one per GPU for DDP."""
    cpus_per_task: int = 8
    """CPU cores per task (data loading)."""
    mem_gb: int | None = None
    """Memory per node in GB; None: the partition's default."""
    timeout_min: int = 240
    """Wall-clock limit of one run's job in minutes; a run stopped by it resumes from ``last.ckpt`` the next
    time the sweep is started."""
    array_parallelism: int = 64
    """At most this many of the sweep's jobs run at once (the SLURM job array's ``%`` limit)."""
    additional: dict = field(default_factory=dict)
    """Other ``#SBATCH`` options, name -> value (``slurm_additional_parameters``)."""


def parse_submitit(raw, where: str = "submitit") -> SubmititConfig:
    """A ``SubmititConfig`` from the plain mapping of a sweep file (None: the defaults).

    Raises ValueError naming an unknown key or a value of the wrong type."""
    if raw is None:
        return SubmititConfig()
    if not isinstance(raw, dict):
        raise ValueError(f"{where}: expected a mapping of {sorted(f.name for f in dataclasses.fields(SubmititConfig))}")
    fields = {f.name: f for f in dataclasses.fields(SubmititConfig)}
    bad = set(raw) - set(fields)
    if bad:
        raise ValueError(f"{where}: unknown key(s) {sorted(bad)}; expected {sorted(fields)}")
    ints = {"nodes", "gpus_per_node", "tasks_per_node", "cpus_per_task", "mem_gb", "timeout_min", "array_parallelism"}
    for key, value in raw.items():
        if value is None and fields[key].default is None:
            continue
        if key in ints and (isinstance(value, bool) or not isinstance(value, int) or value < 0):
            raise ValueError(f"{where}.{key}: expected a non-negative integer, got {value!r}")
        if key == "additional" and not isinstance(value, dict):
            raise ValueError(f"{where}.additional: expected a mapping of #SBATCH options, got {value!r}")
        if key not in ints and key != "additional" and not isinstance(value, str):
            raise ValueError(f"{where}.{key}: expected a string, got {value!r}")
    if raw.get("cluster") not in (None, "slurm", "local", "debug"):
        raise ValueError(f"{where}.cluster: expected slurm, local or debug, got {raw['cluster']!r}")
    return SubmititConfig(**raw)


def import_submitit():
    """The ``submitit`` module. Raises ImportError naming the extra that installs it."""
    try:
        # deferred: an optional extra, only for executor: submitit
        import submitit
    except ImportError as e:
        raise ImportError(f"the submitit executor needs the submitit package, which is not installed: {CLUSTER_EXTRA}") from e
    return submitit


def executor_parameters(cfg: SubmititConfig, job_name: str) -> dict:
    """``AutoExecutor.update_parameters`` keywords of ``cfg``: the shared ones, and the ``slurm_`` ones that
    the other clusters pass over. Unset (None) options are left out."""
    params = {"name": job_name, "timeout_min": cfg.timeout_min, "nodes": cfg.nodes, "gpus_per_node": cfg.gpus_per_node,
              "tasks_per_node": cfg.tasks_per_node, "cpus_per_task": cfg.cpus_per_task, "mem_gb": cfg.mem_gb,
              "slurm_partition": cfg.partition, "slurm_account": cfg.account, "slurm_qos": cfg.qos,
              "slurm_constraint": cfg.constraint, "slurm_array_parallelism": cfg.array_parallelism,
              "slurm_additional_parameters": dict(cfg.additional) or None}
    return {k: v for k, v in params.items() if v is not None}


def make_executor(cfg: SubmititConfig, sweep_dir: Path, job_name: str):
    """A ``submitit.AutoExecutor`` set up from ``cfg``, its files under ``cfg.folder`` or ``sweep_dir/submitit``."""
    submitit = import_submitit()
    folder = Path(cfg.folder) if cfg.folder else Path(sweep_dir) / "submitit" / "%j"
    executor = submitit.AutoExecutor(folder=folder, cluster=cfg.cluster)
    executor.update_parameters(**executor_parameters(cfg, job_name))
    return executor
