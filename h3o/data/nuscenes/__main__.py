"""``python -m h3o.data.nuscenes --nusc-root R --occ3d-gts G --version V --out PREPARED [...]``: convert
Occ3D-nuScenes into the prepared format (the converter is ``h3o.data.nuscenes.converter``)."""

from __future__ import annotations

import argparse

from h3o.data.convert import add_conversion_args, run_cli
from h3o.data.nuscenes.converter import DEFAULT_LABEL_SIZE, convert
from h3o.data.nuscenes.converter import __doc__ as CONVERTER_DOC
from h3o.data.nuscenes.splits import VERSION_SPLITS


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m h3o.data.nuscenes", description=CONVERTER_DOC.split("\n")[0])
    p.add_argument("--nusc-root", required=True, help="nuScenes folder with samples/, sweeps/, <version>/")
    p.add_argument("--occ3d-gts", required=True, help="Occ3D-nuScenes gts/ folder: scene-*/<token>/labels.npz")
    p.add_argument("--version", default="v1.0-trainval", choices=sorted(VERSION_SPLITS))
    p.add_argument("--out", required=True, help="prepared-dataset folder to write")
    p.add_argument("--sweeps", type=int, default=0, help="also project K previous LiDAR sweeps (depth only)")
    p.add_argument("--neighbours", type=int, default=0, help="also write neighbours.npz: the 2D labels of the K nearest "
                   "keyframes of the scene (-1, +1, -2, ...), their cameras in the current ego frame")
    p.add_argument("--seg-dir", help="per-camera 2D semantic maps in Occ3D classes (a segmenter's output), laid out "
                   "like --normals-dir: D/<sample_data filename without suffix>.png|.npy -> labels2d.npz semantics_dense")
    add_conversion_args(p, DEFAULT_LABEL_SIZE, "precomputed normal maps (see docs/DATASETS.md)")
    a = p.parse_args(argv)
    return run_cli(lambda: convert(a.nusc_root, a.occ3d_gts, a.version, a.out, tuple(a.label_size),
                                   a.normals_dir, a.sweeps, a.skip_bad, a.workers, a.limit, a.seg_dir,
                                   a.neighbours), a.verbose)


if __name__ == "__main__":
    raise SystemExit(main())
