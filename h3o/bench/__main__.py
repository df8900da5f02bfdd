"""``python -m h3o.bench --conf FILE [--conf FILE2] [key=value ...]``: the paper's efficiency table.

Prints (and writes with --json / --md / --plot) MACs, parameters, latency, peak memory, stage shares,
the aux-vs-3D training-step ratio, the machine's matmul rate in the run's dtype, how cost scales with
grid and input size, agreement with the fp32 model and ONNX Runtime's latency on the same input, for
the configured model at batch 1 (seeded random weights, or ``--ckpt``'s). ``--side-by-side`` adds
the other of fp32 / bf16 so that one table holds fp32, bf16 and ONNX Runtime. ``--quick`` shortens
everything (for tests and smoke runs).

``--paper``: instead, the paper setting measured (``h3o.bench.paper``): one training step at the paper's shapes
with the renderer casting every supervised pixel of 6 x 900x1600 labels of the sample's and 6 neighbouring
poses (``--paper-rays N``: N of them, the full count extrapolated; the default on a CPU), its peak memory per
stage, the loader's cost per sample on files of the prepared format, and the loader workers one device needs.
``--publish`` keeps its record in docs/results/bench/paper/ and rewrites the block of docs/EFFICIENCY.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from h3o.bench.options import check_measurement_args, measurement_parser
from h3o.bench.paper_setting import CPU_GEOMETRY_CAMERAS, CPU_PAPER_RAYS, FIXTURE_IMAGES, PAPER_LABEL_SIZE, PAPER_NEIGHBOURS
from h3o.config.cli import parse_config_args
from h3o.model.stages import STAGES


def baseline_model(p, args) -> tuple[list[str], object] | None:
    """(the ``--train-baseline`` overrides, the model config of the same files and overrides plus them), or
    None without any; a key outside ``model.`` or a bad one exits naming it."""
    extra = list(args.train_baseline)
    if not extra:
        return None
    # deferred: the config schema imports torch and Lightning
    from h3o.config.load import ConfigError, load_config
    from h3o.config.schema import to_object

    for kv in extra:
        key = kv.split("=", 1)[0]
        if "=" not in kv or not key.startswith("model."):
            p.error(f"--train-baseline {kv!r}: expected model.KEY=VALUE (the training step's model; data and trainer keys do not reach it)")
        if key == "model.renderer.rays_per_sample" or key.startswith("model.grid"):
            p.error(f"--train-baseline {kv!r}: both steps share the batch and the ray count (--train-rays); {key} cannot differ")
    if args.no_train:
        p.error("--train-baseline times a training step; it cannot go with --no-train")
    if args.ckpt:
        p.error("--train-baseline times two configs of the same random init; give it without --ckpt")
    try:
        return extra, to_object(load_config(args.conf, args.overrides + extra)).model
    except ConfigError as e:
        p.exit(2, f"error: --train-baseline: {e}\n")


def build_parser() -> argparse.ArgumentParser:
    p = measurement_parser("python -m h3o.bench", __doc__, "cpu", "cpu or cuda[:i]", 3, "timed runs after one warm-up (median reported)",
                           "1 repeat, small matmul, 3-point scaling sweep", "measure in this process (faster; peak memory less reliable)")
    p.add_argument("--md", metavar="OUT", help="write the markdown report")
    p.add_argument("--plot", metavar="OUT.png", help="write the scaling plot")
    p.add_argument("--amp", choices=["auto", "none", "bf16", "fp16"], default="auto",
                   help="autocast dtype: auto (default) = what trainer.precision=auto picks here (bf16 where native, else fp32); "
                        "bf16 is never measured on a CPU that emulates it")
    p.add_argument("--compile", action="store_true", help="torch.compile each stage (meant for GPU)")
    p.add_argument("--compile-stages", nargs="+", choices=list(STAGES), metavar="STAGE",
                   help=f"torch.compile only these stages ({', '.join(STAGES)}); on CPU the backbone gains, the lifter and 3D head lose")
    p.add_argument("--no-train", action="store_true", help="skip the training-step ratio")
    p.add_argument("--no-scaling", action="store_true", help="skip the scaling sweep")
    p.add_argument("--ckpt", help="h3o.fit checkpoint: its weights and model config (default: seeded random init)")
    p.add_argument("--side-by-side", action="store_true",
                   help="also measure inference in the other of fp32 / bf16: one table of fp32, bf16, ONNX Runtime")
    p.add_argument("--no-onnx", action="store_true", help="skip the ONNX export and ONNX Runtime latency")
    p.add_argument("--cams", type=int, help="cameras per sample (default: those of the prepared dataset at data.root, else 6)")
    p.add_argument("--train-rays", type=int, metavar="N",
                   help="rays per sample of the timed training step (default: the config's model.renderer.rays_per_sample; "
                        "0 = every labelled pixel)")
    p.add_argument("--train-synthetic", action="store_true",
                   help="time the training step on the synthetic batch of 1 even where data.root holds a prepared dataset "
                        "(default: its first data.batch_size training samples, at their real label density)")
    p.add_argument("--train-baseline", action="extend", nargs="+", default=[], metavar="KEY=VALUE",
                   help="also time the training step of the model under these overrides (model.* keys, every KEY=VALUE up "
                        "to the next option, e.g. --train-baseline model.renderer.sampler=grid_sample "
                        "model.renderer.geometry_cache=0; give the run's own overrides before it): both steps on the same "
                        "batch and ray count in the same worker, their timed steps interleaved, with the speed-up of "
                        "the configured one over it")
    p.add_argument("--no-fold-bn", action="store_true",
                   help="time PyTorch inference with its batch norms unfolded (default: folded into the convolutions)")
    paper = p.add_argument_group("the paper setting (--paper)")
    paper.add_argument("--paper", action="store_true",
                       help="measure the paper setting instead: one training step at the paper's shapes, memory per stage, "
                            "the loader's cost and the workers one device needs")
    paper.add_argument("--paper-rays", type=int, metavar="N",
                       help="rays the step renders: 0 = every supervised pixel (the default on CUDA); N > 0 a random N of them, "
                            "the renderer's cost per ray extrapolated to all (default on a CPU: %d)" % CPU_PAPER_RAYS)
    paper.add_argument("--paper-label-size", type=int, nargs=2, metavar=("H", "W"), default=list(PAPER_LABEL_SIZE),
                       help="2D label resolution per camera (default: the nuScenes images' 900 1600)")
    paper.add_argument("--paper-neighbours", type=int, default=PAPER_NEIGHBOURS, metavar="K",
                       help="neighbouring poses whose labels are rendered too (default %(default)s)")
    paper.add_argument("--paper-normals", choices=["dense", "lidar"], default="dense",
                       help="normal labels dense (the paper's foundation-model maps, default) or on the LiDAR pixels only")
    paper.add_argument("--paper-geometry-cameras", type=int, metavar="N",
                       help="cameras whose label geometry (a voxel walk of every label pixel) is walked at once, 0 = all "
                            "(the renderer's own call; default on CUDA); default on a CPU: %d, as all 42 exceed its memory" % CPU_GEOMETRY_CAMERAS)
    paper.add_argument("--loader-samples", type=int, default=2, metavar="N", help="samples the loader measurement writes and reads")
    paper.add_argument("--loader-images", metavar="DIR", default=str(FIXTURE_IMAGES),
                       help="a folder with one nuScenes keyframe's six JPEGs (nuScenes file names) the loader's samples use; "
                            "synthetic JPEGs where it holds none (default %(default)s)")
    paper.add_argument("--publish", action="store_true",
                       help="with --paper: keep the record in docs/results/bench/paper/ and rewrite the block of docs/EFFICIENCY.md")
    return p


PAPER_ONLY = ("paper_rays", "paper_geometry_cameras", "loader_images", "publish")
"""Options that only --paper reads (beside those with defaults, checked against them)."""
NOT_WITH_PAPER = {"ckpt": "--ckpt", "train_baseline": "--train-baseline", "side_by_side": "--side-by-side", "compile": "--compile",
                  "compile_stages": "--compile-stages", "md": "--md", "plot": "--plot", "label_size": "--label-size",
                  "train_rays": "--train-rays"}
"""Options of the inference bench that --paper does not read."""


def check_paper_args(p, args) -> None:
    """Refuse an option the chosen mode does not read (it would do nothing)."""
    defaults = {"paper_label_size": list(PAPER_LABEL_SIZE), "paper_neighbours": PAPER_NEIGHBOURS, "paper_normals": "dense",
                "loader_samples": 2, "loader_images": str(FIXTURE_IMAGES)}
    if not args.paper:
        given = [k for k in PAPER_ONLY if getattr(args, k) not in (None, False, defaults.get(k))]
        given += [k for k, v in defaults.items() if getattr(args, k) != v and k not in given]
        if given:
            p.error(f"--{given[0].replace('_', '-')} goes with --paper")
        return
    for key, flag in NOT_WITH_PAPER.items():
        if getattr(args, key) not in (None, False, []):
            p.error(f"{flag} is an option of the inference bench; --paper does not read it")
    if args.paper_geometry_cameras is not None and args.paper_geometry_cameras < 0:
        p.error(f"--paper-geometry-cameras must be >= 0 (0 = all at once), got {args.paper_geometry_cameras}")
    if args.paper_rays is not None and args.paper_rays < 0:
        p.error(f"--paper-rays must be >= 0 (0 = every supervised pixel), got {args.paper_rays}")
    if min(args.paper_label_size) < 1 or args.paper_neighbours < 0 or args.loader_samples < 1:
        p.error("--paper-label-size must be two positive sizes, --paper-neighbours >= 0 and --loader-samples >= 1")


def paper_main(args, cfg, argv, log) -> dict:
    """``--paper``: measure, print, and write the JSON / the docs' record."""
    # deferred: torch and the model, once the arguments are read
    from h3o.bench.markdown import paper_markdown
    from h3o.bench.paper import publish_paper, run_paper
    from h3o.core.io import atomic_write_json

    res = run_paper(cfg, args.device, args.paper_rays, args.repeats, args.quick, not args.no_isolate, args.paper_label_size,
                    args.paper_neighbours, args.paper_normals, args.loader_samples, Path(args.loader_images), args.amp, args.cams,
                    geometry_cameras=args.paper_geometry_cameras, log=log)
    res["command"] = "python -m h3o.bench " + " ".join(sys.argv[1:] if argv is None else argv)
    print(paper_markdown(res))
    if args.json:
        atomic_write_json(args.json, res)
    if args.publish:
        for path in publish_paper(Path.cwd(), res):
            print(f"published: {path}")
    return res


def main(argv=None) -> dict:
    p = build_parser()
    args, dcfg = parse_config_args(p, argv)
    if not args.conf:
        p.error("give at least one --conf FILE")
    check_measurement_args(p, args)
    check_paper_args(p, args)
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    if args.paper:
        from h3o.config.schema import to_object  # deferred: the config schema imports torch and Lightning

        return paper_main(args, to_object(dcfg), argv, log)
    # deferred: torch and the model, once the arguments are read
    from h3o.bench.markdown import markdown, plot_scaling
    from h3o.bench.run import run_bench
    from h3o.config.schema import to_object
    from h3o.core.io import atomic_write_json, atomic_write_text

    cfg = to_object(dcfg)
    baseline = baseline_model(p, args)
    if args.compile and args.compile_stages:
        p.error("give --compile (every stage) or --compile-stages, not both")
    res = run_bench(cfg, args.device, args.repeats, args.quick, args.amp, args.compile_stages or args.compile, not args.no_isolate,
                    args.label_size, not args.no_train, not args.no_scaling, log, ckpt=args.ckpt,
                    onnx=not args.no_onnx, side_by_side=args.side_by_side, fold_bn=not args.no_fold_bn, n_cams=args.cams,
                    train_rays=args.train_rays, train_data=not args.train_synthetic,
                    train_baseline=baseline)
    res["command"] = "python -m h3o.bench " + " ".join(sys.argv[1:] if argv is None else argv)
    md = markdown(res)
    print(md)
    if args.json:
        atomic_write_json(args.json, res)
    if args.md:
        atomic_write_text(args.md, md)
    if args.plot:
        plot_scaling(res, args.plot)
    return res


if __name__ == "__main__":
    main()
