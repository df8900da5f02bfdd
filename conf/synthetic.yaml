# The CPU demo: the built-in synthetic benchmark (generated on first use) and a small H3O with all
# three auxiliary renderers. `python -m h3o.fit --conf conf/synthetic.yaml` trains and evaluates it
# in about 10 minutes on 2 CPU cores. Precision and length follow the CPU (trainer.precision: auto):
# - native bf16 (AMX or AVX512-BF16): bf16-mixed, 16 epochs = 1024 steps of batch 2;
# - no native bf16 (AVX2 only, e.g. AMD Zen 3): fp32, where a step costs several times more, so
#   7 epochs = 448 steps (trainer.by_precision below; give trainer.max_epochs=16
#   trainer.check_val_every_n_epoch=16 for the full recipe, about 25 minutes there).
# 128 training scenes decoded once into memory (no loader workers: they would share the 2 cores with
# training), 1024 rays per sample shared equally by the heads' supervised pixels, one validation
# at the end (it renders the full reconstruction maps), and four options beyond the paper
# (docs/MODEL.md): density and 2D semantics rendered from the occupancy logits, a Lovasz-softmax
# term, voxel coordinates and a half-resolution level in the 3D head.
name: synthetic_demo
seed: 0
data:
  root: data/synthetic_cpu
  synthetic:
    train: 128
    val: 16
    seed: 0
    grid: cpu
    image_size: [96, 176]
    label_size: [48, 88]
  batch_size: 2
  num_workers: 0
  cache_mib: 1024
model:
  num_classes: 18
  grid: {range_min: [-25.6, -25.6, -1.0], range_max: [25.6, 25.6, 5.4], voxel_size: 0.8}
  # image features at stride 4 (24x44 cells of each 96x176 image) at no measurable step cost over stride 8
  # (conf/sweeps/demo_recipe.yaml, docs/SWEEPS.md)
  backbone: {name: resnet18, out_indices: [1, 2, 3], channels: 32, stride: 4}
  occ_head: {channels: 32, num_blocks: 1, coarse_blocks: 2}
  class_weighting: log_inverse
  # the log-inverse weights to the power 0.75: car IoU up by about 4 and a third fewer false-occupied voxels on
  # each of 3 seeds, mIoU unchanged, RayIoU down by about 1 (conf/sweeps/demo_recipe.yaml, docs/SWEEPS.md)
  class_weight_power: 0.75
  lovasz_weight: 1.0
  lifter: {append_coords: true}
  # initial_density 0.3 /m: the start that left the fog in every seed without 3D labels and
  # matched PyTorch's start with them (conf/sweeps/initial_density.yaml, docs/SWEEPS.md)
  renderer: {step_ratio: 0.5, rays_per_sample: 1024, ray_chunk: 1024, checkpoint: false, density_from: occupancy,
             initial_density: 0.3}
  aux:
    depth: {weight: 0.05}
    semantics: {weight: 0.05, from_occupancy: true}
    normals: {weight: 0.05}
optim:
  # peak rate 4e-3: above 2e-3 in mIoU at stride 4 on each of 3 seeds (conf/sweeps/demo_recipe.yaml, docs/SWEEPS.md)
  lr: 4.0e-3
  weight_decay: 0.01
  warmup_steps: 40
trainer:
  max_epochs: 16
  precision: auto
  by_precision:
    32-true: {max_epochs: 7, check_val_every_n_epoch: 7}
  accelerator: cpu
  devices: 1
  check_val_every_n_epoch: 16
  log_every_n_steps: 10
