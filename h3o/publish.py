"""``python -m h3o.publish RUN_DIR [RUN_DIR ...]``: keep finished runs' records beside the docs.

Run folders (``runs/``) are not in the repository. This writes ``docs/results/runs/<run>.json`` for each
run folder given (its training config, its ``results.json``, the precision and CPU it trained on), the
file README.md's quotes of that run are checked against in every clone (``tests/test_docs.py``). Run it from
the repository's root after the run whose numbers the docs quote, e.g. ``python -m h3o.publish runs/synthetic_demo``
after ``make demo``. A sweep's runs are published by ``python -m h3o.sweep FILE --publish`` instead.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from h3o.sweeps.records import write_run_record


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m h3o.publish", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR", help="a finished run's folder (config.yaml, results.json)")
    args = p.parse_args(argv)
    for run_dir in args.runs:
        try:
            path = write_run_record(run_dir, Path.cwd())
        except (FileNotFoundError, ValueError) as e:
            p.error(str(e))
        print(f"published: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
