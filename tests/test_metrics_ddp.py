"""Two CPU processes over gloo, each on half the samples, give exactly the single-process metrics."""

import numpy as np
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from h3o.metrics import Occ3DMIoU, RayIoU, ReconstructionFScore, SSCMetric, lidar_ray_directions

SHAPE = (12, 10, 4)


def make_samples(n=6):
    rng = np.random.default_rng(11)
    out = []
    for _ in range(n):
        g = np.where(rng.random(SHAPE) < 0.2, rng.integers(0, 17, SHAPE), 17)
        g[:, :, 0] = 11
        p = np.where(rng.random(SHAPE) < 0.2, rng.integers(0, 17, SHAPE), 17)
        out.append((torch.from_numpy(p)[None], torch.from_numpy(g)[None], torch.from_numpy(rng.random(SHAPE) < 0.8)[None]))
    return out


def make_metrics():
    return {
        "occ3d": Occ3DMIoU(),
        "ssc": SSCMetric(num_classes=18, empty_id=17),
        "fscore": ReconstructionFScore(threshold=0.6),
        "rayiou": RayIoU(range_min=(-2.4, -2.0, -0.4), origin=(0.0, 0.0, 0.5), ray_directions=lidar_ray_directions(30)),
    }


def score(samples):
    metrics = make_metrics()
    for p, g, m in samples:
        metrics["occ3d"].update(p, g, m)
        metrics["ssc"].update(p, g, ~m)
        metrics["fscore"].update(p, g, m)
        metrics["rayiou"].update(p, g)
    return {name: m.compute() for name, m in metrics.items()}


def _worker(rank, world, init_file, out_file):
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        res = score(make_samples()[rank::world])
        if rank == 0:
            torch.save(res, out_file)
    finally:
        dist.destroy_process_group()


def test_two_process_gloo_equals_single_process(tmp_path):
    out_file = tmp_path / "ddp.pt"
    mp.spawn(_worker, args=(2, str(tmp_path / "init"), str(out_file)), nprocs=2, join=True)
    ddp = torch.load(out_file)
    single = score(make_samples())
    half = score(make_samples()[0::2])  # the test can fail: one rank alone differs
    assert not torch.equal(half["occ3d"]["confusion"], single["occ3d"]["confusion"])
    for name, res in single.items():
        for key, value in res.items():
            torch.testing.assert_close(ddp[name][key], value, rtol=0, atol=0, equal_nan=True, msg=f"{name}.{key}")
