"""The label-efficiency plot: mIoU and RayIoU against the 3D-label fraction, one line per supervision.

    python -m h3o.label_efficiency runs/sweeps/label_efficiency/results.csv --out docs/img/label_efficiency.png

Reads a sweep's ``results.csv`` (``h3o.sweep``) whose variants are named ``f<fraction>_<supervision>``
(``conf/sweeps/label_efficiency.yaml``: ``f0.2_3d_only``, ``f0.2_lidar2d``, ...). Each point is the
mean over the variant's finished seeds, its error bar the std; a variant without finished seeds is left out.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from h3o.viz.curves import plot


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m h3o.label_efficiency", description=__doc__.split("\n")[0])
    p.add_argument("csv", help="the sweep's results.csv")
    p.add_argument("--out", required=True, help="PNG to write")
    a = p.parse_args(argv)
    if not Path(a.csv).is_file():
        p.error(f"no such file {a.csv}")
    data = plot(a.csv, a.out)
    print(f"wrote {a.out}: " + ", ".join(f"{k} ({len(v)} points)" for k, v in data["miou"].items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
