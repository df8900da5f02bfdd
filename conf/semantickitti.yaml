# The paper's SemanticKITTI SSC setting: left colour camera resized to 192x640, 256x256x32 grid of
# 0.2 m ([0, 51.2] x [-25.6, 25.6] x [-2, 4.4] m in the velodyne frame), 20 classes (0 = empty).
# Prepare the data first (docs/DATASETS.md):
#   python -m h3o.data.semantickitti --root data/semantickitti --out data/semantickitti_prepared
name: semantickitti
seed: 0
data:
  root: data/semantickitti_prepared
  transform:
    image_size: [192, 640]
    brightness: 0.2
    contrast: 0.2
    saturation: 0.2
  batch_size: 1
  num_workers: 6
model:
  num_classes: 20
  grid: {range_min: [0.0, -25.6, -2.0], range_max: [51.2, 25.6, 4.4], voxel_size: 0.2}
  backbone: {name: resnet101, out_indices: [2, 3, 4], channels: 64, stride: 16}
  occ_head: {channels: 64, num_blocks: 2}
  # geometry_cache 0: the training scans do not fit a cache, whose least-recently-used entry is always the next one
  # initial_density 0.3 /m: the synthetic recipe's start, out of the untrained fog (0.69 /m), for every arm
  # alike; measured there (conf/sweeps/initial_density.yaml), not on SemanticKITTI
  renderer: {step_ratio: 0.5, distortion_weight: 0.005, geometry_cache: 0, initial_density: 0.3}
  aux:
    # free rays: the velodyne points beyond the grid (51.2 m ahead, 25.6 m aside); the converter marks no sky
    # (a pixel without a return is 0, no label), so no sky pixel is a free ray here (docs/DATASETS.md)
    depth: {weight: 0.05, free_rays: true}
    semantics: {weight: 0.05}
    normals: {weight: 0.05}
  occ_mask: camera
optim:
  lr: 2.0e-4
  weight_decay: 0.01
  warmup_steps: 500
trainer:
  max_epochs: 24
  accelerator: auto
  devices: auto
