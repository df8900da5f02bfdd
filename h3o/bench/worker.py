"""Runs one measurement job in a fresh process: ``python -m h3o.bench.worker SPEC.json RESULT.json``."""

from __future__ import annotations

import json
import sys

from h3o.bench.measure import JOBS
from h3o.core.io import atomic_write_json


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    src, dst = argv
    job = json.loads(open(src).read())
    if job["kind"] in JOBS:
        run = JOBS[job["kind"]]
    else:
        # deferred: the paper setting's module reaches Lightning through h3o.bench.run; the other jobs never need it
        from h3o.bench.paper import PAPER_JOBS

        run = PAPER_JOBS[job["kind"]]
    result = run(job["spec"])
    atomic_write_json(dst, result)


if __name__ == "__main__":
    main()
