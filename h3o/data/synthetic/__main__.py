"""python -m h3o.data.synthetic --out DIR [--train N --val M --seed S ...]: write the synthetic benchmark."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from h3o.data.synthetic import SyntheticConfig, differing_fields, generate, validate
from h3o.data.synthetic.preview import write_previews


def parse(argv=None) -> argparse.Namespace:
    d = SyntheticConfig()
    p = argparse.ArgumentParser(prog="python -m h3o.data.synthetic", description=__doc__)
    p.add_argument("--out", required=True, help="output folder (new, empty, or a dataset made with the same settings)")
    p.add_argument("--train", type=int, default=d.train, help="number of training scenes")
    p.add_argument("--val", type=int, default=d.val, help="number of validation scenes")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--grid", default=d.grid, help="grid preset: cpu (64x64x8, 0.8 m) or occ3d (200x200x16, 0.4 m)")
    p.add_argument("--image-size", type=int, nargs=2, default=d.image_size, metavar=("H", "W"))
    p.add_argument("--label-size", type=int, nargs=2, default=d.label_size, metavar=("h", "w"))
    p.add_argument("--label-noise", type=float, default=d.label_noise, help="corruption of training 3D labels, 0..1")
    p.add_argument("--jitter-rig", action="store_true", help="perturb the camera calibration per sample")
    p.add_argument("--seg-boundary-px", type=float, default=d.seg_boundary_px, help="dense 2D semantics: largest boundary displacement (label pixels)")
    p.add_argument("--seg-confusion", type=float, default=d.seg_confusion, help="dense 2D semantics: probability of a region's class confusion, 0..1")
    p.add_argument("--neighbours", type=int, default=d.neighbours,
                   help="also render the 2D labels of this many neighbouring poses per sample (even: as many behind as ahead)")
    p.add_argument("--neighbour-step-m", type=float, default=d.neighbour_step_m, help="metres the ego drives between two poses")
    p.add_argument("--workers", type=int, default=1, help="parallel processes")
    p.add_argument("--preview", action="store_true", help="also write PNG mosaics of a few samples to OUT/preview/")
    return p.parse_args(argv)


def fail(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return 2


def main(argv=None) -> int:
    a = parse(argv)
    cfg = SyntheticConfig(train=a.train, val=a.val, seed=a.seed, grid=a.grid, image_size=list(a.image_size),
                          label_size=list(a.label_size), label_noise=a.label_noise, jitter_rig=a.jitter_rig,
                          seg_boundary_px=a.seg_boundary_px, seg_confusion=a.seg_confusion, neighbours=a.neighbours,
                          neighbour_step_m=a.neighbour_step_m)
    out = Path(a.out)
    try:
        validate(cfg)
        if a.workers < 1:
            raise ValueError(f"workers: must be >= 1, got {a.workers}")
        if out.exists() and not out.is_dir():
            raise ValueError(f"out: {out} exists and is not a folder")
        diff = differing_fields(out, cfg)
        if diff:
            raise ValueError(f"out: {out} holds a synthetic dataset made with different {', '.join(diff)}")
        parent = out if out.exists() else next(p for p in out.absolute().parents if p.exists())
        if not os.access(parent, os.W_OK | os.X_OK):
            raise ValueError(f"out: {parent} is not writable")
    except ValueError as e:
        return fail(str(e))
    t0 = time.perf_counter()
    try:
        generate(cfg, out, progress=True, workers=a.workers)
    except FileNotFoundError as e:  # e.g. the rig file missing from a broken install
        return fail(str(e))
    except (ValueError, PermissionError, OSError) as e:
        return fail(f"out: {e}")
    n = cfg.train + cfg.val
    dt = time.perf_counter() - t0
    print(f"wrote {n} scenes to {out} in {dt:.1f} s ({n / max(dt, 1e-9):.2f} scenes/s, {a.workers} worker(s))")
    if a.preview:
        paths = write_previews(out)
        print(f"previews: {out / 'preview'} ({len(paths)} files)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
