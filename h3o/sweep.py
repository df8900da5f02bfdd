"""``python -m h3o.sweep conf/sweeps/NAME.yaml [--dry-run] [--out DIR] [--seeds S ...] [--set k=v]``: ablation sweeps.

A sweep file (docs/SWEEPS.md) names base config files, named variants (extra config files and/or
``key=value`` overrides) and seeds. ``--publish`` then writes the sweep's summary and its findings
(paired comparisons the file names) into the docs (``h3o.sweeps.publish``, ``h3o.sweeps.findings``).
Every (variant, seed) run goes through ``h3o.train.run.fit`` with ``out_dir=<out>/runs`` and
``name=<variant>-seed<k>``; a run whose folder already holds ``results.json`` is skipped, one with
``checkpoints/last.ckpt`` but no results is resumed. Every variant's config is validated before the
first run starts. A run that crashes is recorded as failed
(with its error) and the sweep goes on. ``<out>/results.md`` and ``<out>/results.csv`` hold mean ± std
over seeds per variant; ``<out>/runs.csv`` one row per run.

By default each run trains in a fresh child process, so that its peak memory is its own (a process'
peak RSS never goes down) and a hard crash (out of memory, a segfault) only fails that run.

``--shard K/N`` trains only the K-th of N disjoint parts of the run list (``h3o.sweeps.plan.in_shard``), so N
machines share a sweep; the tables and ``--publish`` show every run found, from its folder or its record.
``--executor submitit`` (or ``executor: submitit`` in the file) submits the runs as cluster jobs instead
(``h3o.sweeps.cluster``; needs the ``cluster`` extra).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path


def _publish(out: Path, sweep, runs) -> None:
    # deferred: the docs' writers, only for --publish
    from h3o.sweeps.findings import publish_findings
    from h3o.sweeps.publish import publish
    from h3o.sweeps.records import write_records
    from h3o.viz.curves import bars

    repo = Path.cwd()
    written = publish(out / "results.csv", sweep.name, repo) + write_records(runs, sweep.name, repo)
    if sweep.plot:
        written.append(bars(out / "results.csv", repo / "docs" / "img" / f"{sweep.name}.png", sweep.name))
    for path in written + publish_findings(sweep, repo):  # the findings read the records just written
        print(f"published: {path}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m h3o.sweep", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sweep", type=Path, help="sweep YAML file (conf/sweeps/*.yaml)")
    p.add_argument("--out", type=Path, help="sweep folder (default: the file's out_dir, else runs/sweeps/<name>)")
    p.add_argument("--dry-run", action="store_true", help="validate every run's config and list the runs; train nothing")
    p.add_argument("--seeds", type=int, nargs="+", help="replace the file's seeds (e.g. a quick one-seed pass)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="extra override of every run, after the file's common ones (repeatable)")
    p.add_argument("--only", nargs="+", metavar="VARIANT", help="train only these variants' runs; the tables "
                   "still show the others from their folders or records")
    p.add_argument("--shard", metavar="K/N", help="train only the K-th of N disjoint parts of the run list (runs K, "
                   "K+N, K+2N, ... in seed-major order), so N machines share the sweep; the tables still show the others")
    p.add_argument("--executor", choices=["local", "submitit"], help="replace the file's executor: train here, or submit "
                   "every run as a job of submitit.AutoExecutor with the file's submitit: settings")
    p.add_argument("--in-process", action="store_true", help="train in this process (peak memory then accumulates over runs)")
    p.add_argument("--publish", action="store_true", help="afterwards copy results.csv to docs/results/<name>.csv, rewrite the "
                   "sweep's marker blocks in README.md and docs/SWEEPS.md (h3o.sweeps.publish), write each finished run's "
                   "record to docs/results/<name>/<run>.json (h3o.sweeps.records) and the file's findings from those records "
                   "(h3o.sweeps.findings); with --dry-run: from the results so far")
    p.add_argument("--publish-findings", action="store_true", help="only rewrite the file's findings blocks in README.md and "
                   "docs/SWEEPS.md from the records in docs/results/<name>/ (h3o.sweeps.findings); no run is read or trained")
    p.add_argument("--no-records", action="store_true", help="train every run that has no folder here, even where "
                   "docs/results/<name>/ holds a record of the same run")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    # deferred: the runs' training (Lightning, torch), once the arguments are read
    from h3o.sweeps.execute import check_variants, load_run, run_sweep
    from h3o.sweeps.plan import SweepError, in_shard, load_sweep, parse_shard, plan_runs
    from h3o.sweeps.records import records_dir
    from h3o.sweeps.stats import aggregate
    from h3o.sweeps.tables import markdown_table, write_tables

    try:
        sweep = load_sweep(args.sweep)
        if args.seeds:
            sweep = replace(sweep, seeds=list(dict.fromkeys(args.seeds)))
        sweep = replace(sweep, overrides=sweep.overrides + args.set)
        if args.executor:
            sweep = replace(sweep, executor=args.executor)
        shard = parse_shard(args.shard) if args.shard else None
        if args.publish_findings:
            from h3o.sweeps.findings import publish_findings

            for path in publish_findings(sweep, Path.cwd()):
                print(f"published: {path}")
            return 0
        records = None if args.no_records else records_dir(Path.cwd(), sweep.name)
        if args.dry_run:
            check_variants(sweep, args.only)  # run_sweep checks them otherwise
            runs = plan_runs(sweep, args.out)
            for i, r in enumerate(runs):
                load_run(r, records)
                if not in_shard(i, shard):
                    continue
                state = ("stale" if r.status == "failed" else "published" if r.record else "finished" if r.results else
                         "resume" if (r.run_dir / "checkpoints" / "last.ckpt").is_file() else "new")
                print(f"{r.variant:<20} seed {r.seed:<4} {state:<9} {r.run_dir}" + (f"  ({r.error})" if r.error else ""))
            mine = f"{sum(in_shard(i, shard) for i in range(len(runs)))} of them in shard {shard}, " if shard else ""
            print(f"{len(runs)} runs, {mine}all configs valid")
            if args.publish:
                out = Path(args.out or sweep.out_dir)
                write_tables(sweep, runs, out)
                _publish(out, sweep, runs)
            return 0
        runs = run_sweep(sweep, args.out, isolate=not args.in_process, records=records, only=args.only, shard=shard)
    except SweepError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out or sweep.out_dir)
    print(markdown_table(sweep, aggregate(runs)))
    print(f"tables: {out / 'results.md'}, {out / 'results.csv'}, {out / 'runs.csv'}")
    if args.publish:
        _publish(out, sweep, runs)
    return 1 if any(r.status == "failed" for r in runs) else 0


if __name__ == "__main__":
    sys.exit(main())
