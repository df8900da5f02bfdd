# The CPU demo: the built-in synthetic benchmark (generated on first use) and a small H3O with all
# three auxiliary renderers. `python -m h3o.fit --conf conf/synthetic.yaml` trains and evaluates it
# in minutes on 2 CPU cores. Recipe (issue 10): bf16 autocast (the CPU's AMX), 12 epochs = 384 steps
# of batch 2, 1024 rays per sample drawn from the most-labelled pixels first, one validation at the
# end (rendering the full reconstruction maps costs about as much as 100 training steps' rays).
# Its mIoU and idle wall time are to be measured (docs/SWEEPS.md, "Findings").
name: synthetic_demo
seed: 0
data:
  root: data/synthetic_cpu
  synthetic:
    train: 64
    val: 16
    seed: 0
    grid: cpu
    image_size: [96, 176]
    label_size: [48, 88]
  batch_size: 2
  num_workers: 2
model:
  num_classes: 18
  grid: {range_min: [-25.6, -25.6, -1.0], range_max: [25.6, 25.6, 5.4], voxel_size: 0.8}
  backbone: {name: resnet18, out_indices: [1, 2, 3], channels: 32, stride: 8}
  occ_head: {channels: 32, num_blocks: 2}
  class_weighting: log_inverse
  renderer: {step_ratio: 0.5, rays_per_sample: 1024, ray_chunk: 1024, checkpoint: false}
  aux:
    depth: {weight: 0.05}
    semantics: {weight: 0.05}
    normals: {weight: 0.05}
optim:
  lr: 2.0e-3
  weight_decay: 0.01
  warmup_steps: 20
trainer:
  max_epochs: 12
  precision: bf16-mixed
  accelerator: cpu
  devices: 1
  check_val_every_n_epoch: 12
  log_every_n_steps: 10
