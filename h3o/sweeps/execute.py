"""Running a sweep: each run trains in a fresh child process (its own peak memory; a hard crash fails only that
run), finished runs are skipped, interrupted ones resumed, a run trained with other settings or code is
reported, and the tables are rewritten after every run."""

from __future__ import annotations

import json
import multiprocessing as mp
import sys
import traceback
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from h3o.config.schema import Config
from h3o.core.hardware import describe_machine, resolve_precision
from h3o.core.io import atomic_write_text, make_dir
from h3o.sweeps.cluster import import_submitit, make_executor
from h3o.sweeps.plan import Run, Shard, Sweep, SweepError, in_shard, plan_runs
from h3o.sweeps.records import config_stale, find_any_record
from h3o.sweeps.tables import write_tables
from h3o.train.folder import code_version
from h3o.train.run import fit


def read_results(run_dir: Path) -> dict | None:
    p = run_dir / "results.json"
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except (json.JSONDecodeError, OSError):
        return None


def stale_keys(run_dir: Path, cfg: DictConfig) -> list[str]:
    """Dotted keys whose value in ``run_dir/config.yaml`` differs from ``cfg`` (``h3o.sweeps.records.config_stale``);
    none without that file. A finished run folder copied from another sweep (the same variant at the same seed
    under another name) is not stale."""
    p = run_dir / "config.yaml"
    if not p.is_file():
        return []
    return config_stale(OmegaConf.to_container(OmegaConf.load(p), resolve=True), cfg)


def other_code(results: dict) -> str:
    """'' when a finished run's ``results.json`` was written by the code installed now, else a note
    naming both versions (``h3o.train.folder.code_version``; 'unknown' for results older than that key)."""
    stored = results.get("code_version")
    if stored == code_version():
        return ""
    return f"trained on code {stored or 'unknown'}, now {code_version()}"


def _child(cfg_yaml: str, resume: bool, error_file: str) -> None:
    """Child-process entry: one fit; a failure leaves its message in ``error_file``."""
    try:
        fit(OmegaConf.merge(OmegaConf.structured(Config), OmegaConf.create(cfg_yaml)), resume=resume, evaluate=True)
    except BaseException as e:  # SystemExit from fit's checks included
        atomic_write_text(Path(error_file), _describe_error(e) + "\n\n" + traceback.format_exc())
        sys.exit(1)


def _describe_error(e: BaseException) -> str:
    msg = str(e).strip().splitlines()
    return f"{type(e).__name__}: {msg[-1] if msg else ''}"[:300]


def published_result(run: Run, records: Path | None) -> tuple[dict | None, Path | None, str]:
    """(results, record path, note) of ``run``'s published record when the run has no folder here: its own
    record in ``records`` or one of another sweep with the same config, seed and precision as this
    machine's (``h3o.sweeps.records.find_any_record``); else (None, None, why a record was not used, ''
    when there is none)."""
    if records is None or run.run_dir.exists():
        return None, None, ""
    precision, _ = resolve_precision(str(run.cfg.trainer.precision), describe_machine(str(run.cfg.trainer.accelerator)))
    published, path, why = find_any_record(records, run.run_dir.name, run.cfg, precision)
    if published is None:
        return None, None, why
    note = other_code(published)
    return published, path, f"from {path}" + (f"; {note}" if note else "")


def execute_run(run: Run, isolate: bool = True, records: Path | None = None) -> Run:
    """Run (or resume, or skip) one run; sets ``status``, ``error`` and ``results``. Never raises
    for a failing run (KeyboardInterrupt still stops the sweep). ``records``: the sweep's folder of
    published run records (``h3o.sweeps.records``), used for a run that has no folder here."""
    load_run(run, records)
    if run.status != "pending":
        return run
    why = run.error  # why a record of this run, if any, was not reused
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
            make_dir(run.run_dir)
            atomic_write_text(error_file, error + "\n\n" + traceback.format_exc())
    return finish_run(run, error, why)


def finish_run(run: Run, error: str, why: str = "") -> Run:
    """Set ``run``'s status from its folder after training: 'done' with its ``results.json`` (``error``: ``why``,
    the note on its record), else 'failed' with ``error`` (or the missing file)."""
    run.results = read_results(run.run_dir)
    if run.results is None:
        run.status, run.error = "failed", error or "no results.json was written"
    else:
        run.status, run.error = "done", why
    return run


def train_job(cfg_yaml: str, resume: bool) -> None:
    """The job a cluster executor runs for one run (``h3o.sweeps.cluster``): one fit of the config in
    ``cfg_yaml``, resumed from its ``last.ckpt`` when ``resume``; a failure propagates to the job's result."""
    fit(OmegaConf.merge(OmegaConf.structured(Config), OmegaConf.create(cfg_yaml)), resume=resume, evaluate=True)


def execute_on_cluster(runs: list[Run], sweep: Sweep, out: Path, records: Path | None = None, log=print,
                       on_finish=lambda run: None) -> list[Run]:
    """Submit every one of ``runs`` that has to train (``load_run``: no finished folder nor usable record) as a
    job of ``sweep.submitit``'s executor, all at once, then wait for them in order, setting each run's status
    as its job ends and calling ``on_finish(run)``. Returns the runs submitted. A job that fails (or the
    executor's error for it) marks its run failed; KeyboardInterrupt cancels the jobs still queued."""
    todo = []
    for run in runs:
        load_run(run, records)
        if run.status == "pending":
            todo.append((run, run.error, (run.run_dir / "checkpoints" / "last.ckpt").is_file()))
        else:
            on_finish(run)
    if not todo:
        return []
    executor = make_executor(sweep.submitit, out, f"h3o-{sweep.name}")
    with executor.batch():  # one job array on SLURM
        jobs = [executor.submit(train_job, OmegaConf.to_yaml(run.cfg), resume) for run, _, resume in todo]
    log(f"[sweep {sweep.name}] submitted {len(jobs)} job(s) to submitit ({executor.cluster})")
    try:
        for (run, why, _), job in zip(todo, jobs):
            try:
                failure = job.exception()  # waits; unlike result(), the debug cluster's opens no debugger
            except KeyboardInterrupt:
                raise
            except BaseException as e:  # submitit's, for a job that ended without a result (timeout, killed)
                failure = e
            finish_run(run, _describe_error(failure) if failure is not None else "", why)
            log(f"[sweep {sweep.name}] {run.variant} seed {run.seed}: {run.status} (job {job.job_id})" + (f" ({run.error})" if run.error else ""))
            on_finish(run)
    except KeyboardInterrupt:
        for job in jobs:
            job.cancel(check=False)
        raise
    return [run for run, _, _ in todo]


def load_run(run: Run, records: Path | None = None) -> Run:
    """Fill ``run`` from what exists without training it: its finished folder or a published record
    (status ``skipped``), a finished folder of another config (``failed``), else status ``pending``
    (``error``: why a record of the run, if any, was not reused)."""
    done = read_results(run.run_dir)
    if done is not None:
        run.record = None
        stale = stale_keys(run.run_dir, run.cfg)
        if stale:  # never reuse a result trained with other settings under this run's name
            run.status, run.results, run.error = "failed", None, _stale_error(run.run_dir, stale)
        else:
            # reused all the same (configs decide what a run is): a fix that changes results needs the
            # folder moved aside, which this note prompts
            run.status, run.results, run.error = "skipped", done, other_code(done)
        return run
    published, run.record, why = published_result(run, records)  # none where the run has a folder
    run.status, run.results, run.error = "skipped" if published is not None else "pending", published, why
    return run


def _stale_error(run_dir: Path, stale: list[str]) -> str:
    return f"{run_dir} finished with another config ({', '.join(stale[:5])}); delete that folder or choose another --out"


def check_variants(sweep: Sweep, names: list[str] | None) -> None:
    """Raise ``SweepError`` naming every one of ``names`` that is not a variant of ``sweep``."""
    known = [v.name for v in sweep.variants]
    unknown = [n for n in names or [] if n not in known]
    if unknown:
        raise SweepError(f"--only: no variant {', '.join(map(repr, unknown))} in sweep {sweep.name!r} "
                         f"(its variants: {', '.join(known)})")


def run_sweep(sweep: Sweep, out_dir: str | Path | None = None, isolate: bool = True, log=print,
              records: Path | None = None, only: list[str] | None = None, shard: Shard | None = None) -> list[Run]:
    """Validate every run, then execute them in order, rewriting the tables after each run. With ``records``
    (the sweep's folder of published records, ``h3o.sweeps.records.records_dir``), a run without a folder
    here reuses its record when that is one of the same run. With ``only`` (variant names) or ``shard``
    (``h3o.sweeps.plan.in_shard``), the other runs are not trained; the tables still show them from their
    folders or records. ``sweep.executor`` 'submitit' trains the runs as cluster jobs (``execute_on_cluster``);
    ``isolate`` applies to the local executor."""
    out = Path(out_dir or sweep.out_dir)
    runs = plan_runs(sweep, out)
    check_variants(sweep, only)
    if sweep.executor == "submitit":
        try:
            import_submitit()
        except ImportError as e:
            raise SweepError(str(e)) from None
    make_dir(out)
    mine = [in_shard(i, shard) and not (only and run.variant not in only) for i, run in enumerate(runs)]
    for run, train in zip(runs, mine):
        if not train:
            load_run(run, records)
    todo = [(i, run) for i, (run, train) in enumerate(zip(runs, mine)) if train]
    if sweep.executor == "submitit":
        execute_on_cluster([run for _, run in todo], sweep, out, records, log, on_finish=lambda _: write_tables(sweep, runs, out))
        write_tables(sweep, runs, out)
        return runs
    for i, run in todo:
        log(f"[sweep {sweep.name}] run {i + 1}/{len(runs)}: {run.variant} seed {run.seed} -> {run.run_dir}")
        execute_run(run, isolate=isolate, records=records)
        log(f"[sweep {sweep.name}] {run.variant} seed {run.seed}: {run.status}" + (f" ({run.error})" if run.error else ""))
        write_tables(sweep, runs, out)
    if not todo:
        write_tables(sweep, runs, out)
    return runs
