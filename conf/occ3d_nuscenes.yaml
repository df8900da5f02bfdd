# The paper's Occ3D-nuScenes setting: ResNet101 + FPN (stride 16, C = 64), 6 x 352x704 input,
# 200x200x16 grid of 0.4 m, AdamW lr 2e-4, batch 8, 24 epochs, aux weights 0.05/0.05/0.05, distortion
# 0.005, ray step 0.5 x voxel. Prepare the data first (docs/DATASETS.md):
#   python -m h3o.data.nuscenes --nusc-root data/nuscenes --occ3d-gts data/occ3d/gts --out data/occ3d_prepared
name: occ3d_nuscenes
seed: 0
data:
  root: data/occ3d_prepared
  transform:
    image_size: [352, 704]
    keep_aspect: true          # 900x1600 -> 396x704, bottom crop to 352x704
    resize_range: [0.94, 1.11]
    flip_prob: 0.5
    brightness: 0.2
    contrast: 0.2
    saturation: 0.2
  batch_size: 1                # per GPU: 8 GPUs x 1 = the paper's batch 8
  num_workers: 6
model:
  num_classes: 18
  grid: {range_min: [-40.0, -40.0, -1.0], range_max: [40.0, 40.0, 5.4], voxel_size: 0.4}
  backbone: {name: resnet101, out_indices: [2, 3, 4], channels: 64, stride: 16, weights: null}
  occ_head: {channels: 64, num_blocks: 3}
  # geometry_cache 0: 28k training samples never fit a cache, whose least-recently-used entry is always the next one
  # initial_density 0.3 /m: the synthetic recipe's start, out of the untrained fog (0.69 /m), for every arm
  # alike; measured there (conf/sweeps/initial_density.yaml), not on nuScenes
  renderer: {step_ratio: 0.5, distortion_weight: 0.005, rays_per_sample: 0, ray_chunk: 16384, checkpoint: false, geometry_cache: 0,
             initial_density: 0.3}
  aux:
    # free rays: the LiDAR points beyond the grid (the sensor reaches past its 40 m); the converter marks no
    # sky (a pixel without a return is 0, no label), so no sky pixel is a free ray here (docs/DATASETS.md)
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
  strategy: auto
  ckpt_every_n_steps: 1000
