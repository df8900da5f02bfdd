"""The paper-setting measurement (``python -m h3o.bench --paper``): its arithmetic by hand, its batch and loader
files, its arguments, its table and docs block, and the chunked render it relies on."""

import json
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from omegaconf import OmegaConf

from h3o.bench.markdown import paper_block, paper_markdown
from h3o.bench.paper import (
    RECORDS,
    MemoryWindows,
    extrapolate,
    loader_job,
    neighbour_offsets,
    neighbour_poses,
    paper_batch,
    paper_rays,
    paper_step_job,
    publish_paper,
    read_records,
    supervised_pixels,
    workers_needed,
    write_loader_dataset,
)
from h3o.bench.paper_setting import CPU_PAPER_RAYS, LIDAR_PIXELS, lidar_fraction
from h3o.bench.peak_rss import release_cpu_heap
from h3o.core.doc_blocks import blocks_in
from h3o.data.aux_labels import DEFAULT_LABELS
from h3o.data.dataset import PreparedDataset
from h3o.data.transforms import Transform, TransformConfig
from h3o.model.heads import AuxConfig, build_heads
from h3o.model.net import ModelConfig
from h3o.model.renderer import RendererConfig, VolumeRenderer

ROOT = Path(__file__).resolve().parents[1]
TINY = {
    "grid": {"range_min": [-12.8, -12.8, -1.0], "range_max": [12.8, 12.8, 5.4], "voxel_size": 1.6},
    "backbone": {"name": "resnet18", "channels": 8, "out_indices": [2, 3], "stride": 8},
    "occ_head": {"channels": 8, "num_blocks": 1},
    "renderer": {"ray_chunk": 256, "geometry_cache": 0},
}


def tiny_cfg() -> ModelConfig:
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(ModelConfig), TINY))


# ------------------------------------------------------------------ arithmetic by hand
def test_workers_needed_by_hand():
    assert workers_needed(0.9, 1, 0.4) == 3  # 2.25 batches' worth of loading per step
    assert workers_needed(0.8, 1, 0.4) == 2  # exactly 2
    assert workers_needed(0.3, 8, 1.0) == 3  # a batch of 8 takes 2.4 s to load
    assert workers_needed(0.01, 1, 10.0) == 1  # a fast loader still needs one worker
    with pytest.raises(ValueError):
        workers_needed(1.0, 1, 0.0)


def test_extrapolation_by_hand():
    """3.0 s at 1000 rays, 2.0 s at 250: 1/750 s a ray; 4000 rays cost 3.0 + 3000/750 = 7.0 s."""
    e = extrapolate(3.0, 1000, 2.0, 250, 4000)
    assert e["renderer_s_per_ray"] == pytest.approx(1 / 750)
    assert e["step_s_extrapolated"] == pytest.approx(7.0)
    assert extrapolate(2.0, 1000, 2.1, 250, 4000)["step_s_extrapolated"] == 2.0  # a negative difference is noise: 0 a ray
    with pytest.raises(ValueError):
        extrapolate(3.0, 1000, 2.0, 1000, 4000)


def test_lidar_density_is_the_keyframes_point_count():
    """22,152 LiDAR pixels a pose: 0.256 % of 6 x 900x1600, all pixels of a map too small to hold them."""
    assert LIDAR_PIXELS == 22152
    assert lidar_fraction((900, 1600)) == pytest.approx(22152 / 8_640_000)
    assert lidar_fraction((225, 400)) == pytest.approx(16 * 22152 / 8_640_000)
    assert lidar_fraction((45, 80)) == 1.0


def test_paper_rays_defaults():
    assert paper_rays("cuda", None)[0] == 0 and paper_rays("cuda:1", None)[0] == 0
    assert paper_rays("cpu", None)[0] == CPU_PAPER_RAYS
    assert paper_rays("cpu", 0)[0] == 0 and paper_rays("cuda", 500) == (500, "a random 500 of them (--paper-rays)")
    with pytest.raises(ValueError):
        paper_rays("cpu", -1)


def test_neighbour_poses_drive_along_ego_x():
    assert neighbour_offsets(6) == [-1, 1, -2, 2, -3, 3]
    T = torch.eye(4).repeat(2, 1, 1)
    T[1, 1, 3] = 0.5
    P = neighbour_poses(T, [-1, 2], spacing=2.5)
    assert P.shape == (2, 2, 4, 4)
    assert torch.equal(P[0, :, 0, 3], torch.tensor([-2.5, -2.5])) and torch.equal(P[1, :, 0, 3], torch.tensor([5.0, 5.0]))
    assert torch.equal(P[1, 1, 1, 3], torch.tensor(0.5)) and torch.equal(P[..., :3, :3], T[None, :, :3, :3].expand(2, -1, -1, -1))


# ------------------------------------------------------------------ the batch
def test_paper_batch_densities_and_neighbour_views():
    cfg = tiny_cfg()
    b = paper_batch(cfg, DEFAULT_LABELS, 6, (32, 64), (30, 40), neighbours=2, lidar_fraction=0.05)
    assert b["depth"].shape == (1, 6, 30, 40) and b["nb_depth"].shape == (1, 2, 6, 30, 40)
    assert b["nb_normals"].shape == (1, 2, 6, 3, 30, 40) and b["nb_cam2ego"].shape == (1, 2, 6, 4, 4)
    assert b["nb_offsets"].tolist() == [[-1, 1]]
    hit = b["normals"].abs().sum(2) > 0  # dense normals: every pixel meeting the scene
    lidar = b["depth"] > 0
    assert bool((lidar <= hit).all()) and torch.equal(lidar, b["semantics"] != 255)
    assert 0.03 < lidar.float().mean().item() < 0.07  # drawn at 5 % of all pixels
    assert hit.float().mean().item() > 0.4
    sparse = paper_batch(cfg, DEFAULT_LABELS, 6, (32, 64), (30, 40), neighbours=0, lidar_fraction=0.05, normals="lidar")
    assert torch.equal(sparse["normals"].abs().sum(2) > 0, sparse["depth"] > 0) and "nb_depth" not in sparse


def test_supervised_pixels_are_the_rays_an_every_pixel_render_casts():
    """``supervised_pixels`` counts what ``rays_per_sample=0`` renders, the neighbour views included."""
    from h3o.lit.module import H3OModule
    from h3o.lit.optim import OptimConfig

    cfg = tiny_cfg()
    m = H3OModule(cfg, OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)])
    b = paper_batch(cfg, m.data_label_specs(), 6, (32, 64), (12, 20), neighbours=2, lidar_fraction=0.05)
    n = supervised_pixels(m.renderer, b)
    counts = {}
    with torch.no_grad():
        m.compute_losses(b, render=True, counts=counts)
    assert counts["num_rays"] == n and 0 < n < 3 * 6 * 12 * 20
    assert 0 < counts["rays/neighbour"] < n


def test_label_geometry_walked_a_few_cameras_at_a_time_equals_the_renderers():
    """``seed_label_geometry`` stores what the renderer's own call computes, under the key its forward looks up."""
    from h3o.bench.paper import seed_label_geometry
    from h3o.lit.module import H3OModule
    from h3o.lit.optim import OptimConfig

    cfg = tiny_cfg()
    cfg.renderer.geometry_cache = 4
    m = H3OModule(cfg, OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)])
    b = paper_batch(cfg, m.data_label_specs(), 6, (32, 64), (12, 20), neighbours=2, lidar_fraction=0.05)
    merged, _ = m.renderer.with_neighbours(b)
    surface, kept, _ = m.renderer.label_geometry(merged, with_classes=False)
    m.renderer.geometry.store.clear()
    assert seed_label_geometry(m.renderer, b, cameras=4)
    misses = m.renderer.geometry.misses
    surface2, kept2, _ = m.renderer.label_geometry(merged, with_classes=False)
    assert m.renderer.geometry.misses == misses  # taken from the cache
    assert torch.equal(kept, kept2) and 0 < int(kept.sum()) < kept.numel()
    assert (surface is None and surface2 is None) or torch.equal(surface, surface2)  # the surface where a head reads it


# ------------------------------------------------------------------ the step and the memory windows
def test_paper_step_job_subset_and_every_pixel(monkeypatch):
    """Every pixel: no extrapolation; a subset: steps at a quarter of it too. The label geometry's voxel walk runs
    once a job (timed alone, cached for the steps) and is added back to the full step (geometry_cache 0)."""
    import h3o.model.renderer as renderer

    walks = []
    kept = renderer.kept_pixel_mask
    monkeypatch.setattr(renderer, "kept_pixel_mask", lambda *a, **k: walks.append(1) or kept(*a, **k))
    spec = {"model": json.loads(json.dumps(OmegaConf.to_container(OmegaConf.structured(tiny_cfg())))), "n_cams": 2,
            "image_size": [32, 64], "label_size": [12, 20], "neighbours": 1, "lidar_fraction": 0.05, "normals": "dense",
            "device": "cpu", "amp": "none", "repeats": 1}
    every = paper_step_job(spec | {"rays": 0})
    assert len(walks) == 1
    assert every["num_rays"] == every["full_rays"] and not every["extrapolated"]
    assert every["label_pixels"] == 2 * 2 * 12 * 20 and every["geometry_cache"] == 0
    assert every["step_s_full"] == pytest.approx(every["step_s"] + every["geometry_s"])
    assert set(every["stage_s"]) == {"backbone", "lifter", "occ_head", "renderer", "backward"}
    some = paper_step_job(spec | {"rays": 40})
    assert some["num_rays"] == 40 and some["num_rays_small"] == 10 and some["extrapolated"]
    assert some["full_rays"] == every["full_rays"]
    e = extrapolate(some["step_s"], 40, some["step_s_small"], 10, some["full_rays"])
    assert some["step_s_full"] == pytest.approx(e["step_s_extrapolated"] + some["geometry_s"])


def test_memory_windows_attribute_a_buffer_to_its_stretch():
    if not Path("/proc/self/clear_refs").exists():
        pytest.skip("needs Linux's /proc/self/clear_refs")
    release_cpu_heap()
    w = MemoryWindows("cpu")
    w.start("small")
    torch.ones(1000)
    w.mark("big")
    x = torch.ones(50_000_000)  # 200 MB, touched
    w.mark("after")
    del x
    w.done()
    if not w.ok:
        pytest.skip(w.method)
    assert w.peaks["big"] >= 190e6 and w.peaks["small"] < 50e6
    assert w.total == w.peaks["big"]


# ------------------------------------------------------------------ the loader on a tiny prepared dataset
def test_loader_cost_on_files_of_the_prepared_format(tmp_path):
    info = write_loader_dataset(tmp_path, samples=1, label_size=(9, 16), neighbours=2, grid=tiny_cfg().grid, images=None,
                                log=lambda s: None)
    assert info["images_from"].startswith("synthetic") and info["image_size"] == [900, 1600]
    sdir = tmp_path / "samples" / "paper_000"
    assert info["bytes_per_sample"]["jpeg"] == sum(p.stat().st_size for p in sdir.glob("*.jpg"))
    assert info["bytes_per_sample"]["neighbours"] == (sdir / "neighbours.npz").stat().st_size
    # the files read back through the project's reader at the written shapes
    tf = Transform(TransformConfig(image_size=[32, 64], keep_aspect=True), train=True)
    s = PreparedDataset(tmp_path, "train", tf, neighbours=2)[0]
    assert s["images"].shape == (6, 3, 32, 64) and s["depth"].shape == (6, 9, 16) and s["nb_normals"].shape == (2, 6, 3, 9, 16)
    assert s["nb_offsets"].tolist() == [-1, 1]
    assert int((s["depth"] > 0).sum()) == int((s["semantics"] != 255).sum()) > 0
    r = loader_job({"root": str(tmp_path), "transform": {"image_size": [32, 64], "keep_aspect": True}, "neighbours": 2,
                    "repeats": 2})
    assert r["reads"] == 2 and r["torch_threads"] == 1
    parts = r["decode_s"] + r["labels_s"] + r["transform_s"] + r["contract_s"]
    assert r["decode_s"] > 0 and r["transform_s"] > 0 and 0.3 * parts < r["total_s"] < 3 * parts + 0.05
    assert r["other_s"] == pytest.approx(max(0.0, r["total_s"] - parts), abs=1e-9)


def test_loader_files_hold_predicted_like_normals():
    """The written normals are unit where the scene gives one, zero elsewhere, and not the scene's exact few values."""
    from h3o.bench.paper import predicted_normals

    n = torch.zeros(2, 3, 4, 5)
    n[:, 2, :2] = 1.0  # a flat ground seen by both cameras
    out = predicted_normals({"normals": n, "depth": torch.ones(2, 4, 5)}, torch.Generator().manual_seed(0))
    has = n.abs().sum(1) > 0
    assert torch.allclose(out["normals"].norm(dim=1)[has], torch.ones(int(has.sum())))
    assert torch.equal(out["normals"].abs().sum(1) > 0, has) and torch.equal(out["depth"], torch.ones(2, 4, 5))
    assert len(torch.unique(out["normals"][:, 0][has])) == int(has.sum())


# ------------------------------------------------------------------ arguments
def run_main(args, capsys):
    from h3o.bench.__main__ import main

    with pytest.raises(SystemExit) as e:
        main(["--conf", "conf/occ3d_nuscenes.yaml", *args])
    return e.value.code, capsys.readouterr().err


@pytest.mark.parametrize("args, says", [
    (["--paper-rays", "5"], "--paper-rays goes with --paper"),
    (["--publish"], "--publish goes with --paper"),
    (["--paper-neighbours", "2"], "--paper-neighbours goes with --paper"),
    (["--paper", "--ckpt", "x.ckpt"], "--ckpt is an option of the inference bench"),
    (["--paper", "--train-baseline", "model.renderer.jitter=false"], "--train-baseline is an option of the inference bench"),
    (["--paper", "--paper-rays", "-1"], "--paper-rays must be >= 0"),
    (["--paper", "--loader-samples", "0"], "--loader-samples >= 1"),
    (["--paper-geometry-cameras", "6"], "--paper-geometry-cameras goes with --paper"),
    (["--paper", "--paper-geometry-cameras", "-2"], "--paper-geometry-cameras must be >= 0"),
])
def test_paper_arguments_refused(args, says, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    code, err = run_main(args, capsys)
    assert code == 2 and says in err, err


def test_paper_arguments_reach_the_measurement(monkeypatch, capsys):
    """The options' values as run_paper receives them (the measurement itself replaced)."""
    import h3o.bench.paper as paper
    from h3o.bench.__main__ import main

    seen = {}

    def fake(cfg, device, rays, repeats, quick, isolate, label_size, neighbours, normals, samples, images, amp, cams, log,
             geometry_cameras):
        seen.update(device=device, rays=rays, label_size=label_size, neighbours=neighbours, normals=normals, samples=samples,
                    isolate=isolate, name=cfg.name, geometry_cameras=geometry_cameras)
        raise SystemExit(0)

    monkeypatch.chdir(ROOT)
    monkeypatch.setattr(paper, "run_paper", fake)
    with pytest.raises(SystemExit):
        main(["--conf", "conf/occ3d_nuscenes.yaml", "--paper", "--paper-rays", "100", "--paper-label-size", "45", "80",
              "--paper-neighbours", "2", "--paper-normals", "lidar", "--loader-samples", "3", "--no-isolate",
              "--paper-geometry-cameras", "4"])
    assert seen == {"device": "cpu", "rays": 100, "label_size": [45, 80], "neighbours": 2, "normals": "lidar", "samples": 3,
                    "isolate": False, "name": "occ3d_nuscenes", "geometry_cameras": 4}


# ------------------------------------------------------------------ the table and the docs block
def known_result(extrapolated=True) -> dict:
    """A paper result by hand: 5 s more for 49,152 rays more, so the 30 M rays take 20 + 5 / 49152 x (30,000,000 - 65,536)
    = 3065.09 s, 3165.09 s with the 100 s label geometry; 2.4 s of loading against it: 1 worker."""
    train = {"label_size": [900, 1600], "neighbours": 6, "label_pixels": 60_480_000, "lidar_fraction": 22152 / 8_640_000,
             "normals": "dense", "full_rays": 30_000_000, "num_rays": 65536, "neighbour_rays": 56000, "heads": ["depth", "semantics", "normals"],
             "ray_chunk": 16384, "geometry_cache": 0, "geometry_s": 100.0, "geometry_peak_mem_bytes": 5e9, "geometry_cameras": 6, "step_s": 20.0, "step_s_3d": 12.5,
             "peak_mem_bytes": 9.0e9, "peak_mem_bytes_3d": 6.0e9, "peak_mem_method": "peak RSS (test)",
             "stage_s": {"backbone": 4.0, "lifter": 1.0, "occ_head": 3.0, "renderer": 2.0, "backward": 9.0},
             "stage_peak_mem_bytes": {"backbone": 2e9, "lifter": 3e9, "occ_head": 4e9, "renderer": 5e9, "backward": 9e9, "other": 4.5e9},
             "extrapolated": extrapolated}
    if extrapolated:
        train |= {"num_rays_small": 16384, "step_s_small": 15.0, "renderer_s_per_ray": 5.0 / 49152,
                  "step_s_extrapolated": 20.0 + 5.0 / 49152 * (30_000_000 - 65536)}
    train["step_s_full"] = train.get("step_s_extrapolated", 20.0) + 100.0
    loader = {"decode_s": 0.1, "labels_s": 2.0, "transform_s": 0.2, "contract_s": 0.05, "other_s": 0.05, "total_s": 2.4, "reads": 6,
              "peak_mem_bytes": 3.25e9, "peak_mem_method": "peak RSS (test)",
              "images_from": "fixture", "image_size": [900, 1600], "samples": 2,
              "bytes_per_sample": {"jpeg": 900_000, "labels2d": 60_000_000, "neighbours": 360_000_000, "occ": 3000}}
    return {"mode": "paper", "name": "occ3d_nuscenes", "backbone": "resnet101", "n_cams": 6, "image_size": [352, 704],
            "grid_shape": [200, 200, 16], "device": "CPU test", "device_kind": "cpu", "amp": "none", "repeats": 3,
            "rays_from": "a random 65536 of them", "train": train, "loader": loader, "batch_size": 1,
            "workers_step_s": train["step_s_full"], "workers_needed": workers_needed(2.4, 1, train["step_s_full"])}


def test_paper_table_known_answer():
    md = paper_markdown(known_result())
    assert md.startswith("# H3O paper setting, measured: occ3d_nuscenes\n")
    for line in [
        "| 3D loss only | 0 | 12.50 | 6.00 |",
        "| + depth, semantics, normals, measured | 65536 (56000 from neighbouring poses) | 20.00 | 9.00 |",
        "| + depth, semantics, normals, every supervised pixel, **extrapolated** | 30000000 | 3065.09 | not extrapolated |",
        "| label geometry of every label pixel (LiDAR surface, beyond-grid mask), once, 6 cameras at a time | | 100.00 | 5.00 |",
        "| **the step at every supervised pixel, its label geometry included** (extrapolated) | 30000000 | **3165.09** | |",
        "| backbone | 4.00 | 2.00 |",
        "| backward | 9.00 | 9.00 |",
        "| other (3D loss, glue) | 1.00 | 4.50 |",
        "| read the label files (.npz) | 2.000 |",
        "| the rest of PreparedDataset[i] (neighbour views' movable-class pixels dropped) | 0.050 |",
        "| total (PreparedDataset[i]) | 2.400 |",
        "A worker's peak memory over one read: 3.25 GB (peak RSS (test)).",
        "Loader workers one device needs: ceil(2.400 s x batch 1 / 3165.09 s, the full step (extrapolated)) = **1**.",
    ]:
        assert "\n" + line + "\n" in md, line
    assert "101.73 µs for each ray more" in md and "(60.5 M label pixels)" in md and "on 0.26 % of the" in md
    measured = paper_markdown(known_result(extrapolated=False))
    assert "extrapolated" not in measured.replace("not extrapolated", "")
    assert "| **the step at every supervised pixel, its label geometry included** | 30000000 | **120.00** | |" in measured


def test_paper_block_and_publish(tmp_path):
    source = "results/bench/paper"
    assert paper_block([], source).startswith("No record in `docs/results/bench/paper/` yet")
    r = known_result()
    block = paper_block([("cpu", r)], source)
    assert paper_markdown(r, title=False).rstrip("\n") in block and "**cpu**" in block
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "EFFICIENCY.md").write_text("intro\n<!-- bench:paper begin -->\nold\n<!-- bench:paper end -->\nrest\n")
    written = publish_paper(tmp_path, r)
    assert written == [tmp_path / RECORDS / "cpu.json", docs / "EFFICIENCY.md"]
    text = (docs / "EFFICIENCY.md").read_text()
    assert blocks_in(text, "paper", "bench") == [paper_block(read_records(tmp_path / RECORDS), source)]
    assert text.startswith("intro\n") and text.endswith("rest\n")


def test_docs_paper_block_is_the_generators_output():
    """docs/EFFICIENCY.md's block is what ``--publish`` writes from the records kept in the repository."""
    text = (ROOT / "docs" / "EFFICIENCY.md").read_text()
    blocks = blocks_in(text, "paper", "bench")
    assert len(blocks) == 1, "docs/EFFICIENCY.md holds no <!-- bench:paper begin --> block"
    assert blocks[0] == paper_block(read_records(ROOT / RECORDS), "results/bench/paper"), \
        "the paper block is not the generator's output; rerun python -m h3o.bench --paper ... --publish"


# ------------------------------------------------------------------ the chunked render the paper setting needs
RMIN, RMAX, VOX = [-8.0, -8.0, -2.0], [8.0, 8.0, 2.0], 0.4  # 40 x 40 x 10 voxels


def chunked_render(chunk: int, checkpoint: bool, sampler: str, feats: torch.Tensor, batch: dict):
    torch.manual_seed(0)  # the same weights for every chunking
    heads = build_heads(AuxConfig(), 4, 5)
    rc = RendererConfig(jitter=False, checkpoint=checkpoint, near=0.0, sampler=sampler, rays_per_sample=0, ray_chunk=chunk,
                        beyond_grid="supervise")
    r = VolumeRenderer(rc, heads, 4, RMIN, RMAX, VOX).double().train()
    f = feats.clone().requires_grad_(True)
    losses, info = r(f, batch)
    sum(losses.values()).backward()
    return {k: v.item() for k, v in losses.items()}, f.grad, torch.cat([p.grad.flatten() for p in r.parameters()]), info


@pytest.mark.parametrize("sampler", ["stencil", "grid_sample"])
def test_chunked_render_equals_one_chunk_float64(sampler):
    """Every labelled pixel rendered in chunks of 7 rays, with and without activation checkpointing, against one
    chunk of all 100 rays: the same losses and gradients (features and parameters) to float64 rounding."""
    g = torch.Generator().manual_seed(5)
    B, N = 2, 2
    T = torch.eye(4, dtype=torch.float64).repeat(B, N, 1, 1)
    T[..., :3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    T[..., :3, 3] = torch.rand(B, N, 3, generator=g, dtype=torch.float64) * 2 - 1
    K = torch.tensor([[5.0, 0.0, 2.0], [0.0, 5.0, 2.0], [0.0, 0.0, 1.0]], dtype=torch.float64).expand(B, N, 3, 3).clone()
    depth = torch.rand(B, N, 5, 5, generator=g, dtype=torch.float64) * 8
    batch = {"cam2ego": T, "label_intrinsics": K, "depth": depth, "semantics": torch.randint(0, 5, (B, N, 5, 5), generator=g),
             "normals": F.normalize(torch.randn(B, N, 3, 5, 5, generator=g, dtype=torch.float64), dim=2)}
    feats = torch.randn(B, 4, 40, 40, 10, generator=g, dtype=torch.float64) * 0.5
    ref_l, ref_f, ref_p, info = chunked_render(1000, False, sampler, feats, batch)
    assert info["num_rays"] == 100
    for checkpoint in (False, True):
        losses, gf, gp, _ = chunked_render(7, checkpoint, sampler, feats, batch)
        assert losses.keys() == ref_l.keys()
        for k in ref_l:
            assert losses[k] == pytest.approx(ref_l[k], rel=1e-12, abs=1e-15), (k, checkpoint)
        assert torch.allclose(gf, ref_f, rtol=1e-10, atol=1e-14) and torch.allclose(gp, ref_p, rtol=1e-10, atol=1e-14)
