# The untrained volume's density (model.renderer.initial_density): PyTorch's initialisation (0: fog,
# p_free ~ 1/K) against starts of 0.01, 0.1 and 0.3 per metre (0.01: nearly empty; 0.1: a ray's mean free
# path about the median LiDAR depth), with all 3D labels and with none; all three heads with LiDAR 2D
# semantics, 1024 rays a sample, 3 seeds; 0 against 0.3 also at 3D-label fractions 0.05 and 1.
#   python -m h3o.sweep conf/sweeps/initial_density.yaml [--dry-run] [--seeds 0] [--publish]
# The demo config (conf/synthetic.yaml) at 4 epochs (256 updates), rendered depth pulled to the first
# LiDAR-surface voxel along each ray.
name: initial_density
description: >
  initial density 0 (default initialisation) / 0.01 / 0.1 / 0.3 per metre x 3D-label fraction 0 / 1
  (0 / 0.3 also at 0.05), all three heads
  with LiDAR 2D semantics, 1024 rays a sample, on the synthetic benchmark (the CPU demo at 4 epochs).
base: [conf/synthetic.yaml, conf/experiments/depth_voxel_entry.yaml]
overrides:
  - model.backbone.stride=8  # every run of this sweep read stride-8 image features
  - optim.lr=2.0e-3  # and trained at peak rate 2e-3
  - model.class_weight_power=1.0  # with the class weights at full strength
  - trainer.max_epochs=4
  - trainer.check_val_every_n_epoch=4
  - trainer.log_every_n_steps=8
  - trainer.progress_bar=false
  - model.renderer.rays_per_sample=1024
seeds: [0, 1, 2]
out_dir: runs/sweeps/initial_density
variants:
  f0_d0: [data.occ_label_fraction=0.0, model.renderer.initial_density=0.0]
  f0_d0.01: [data.occ_label_fraction=0.0, model.renderer.initial_density=0.01]
  f0_d0.1: [data.occ_label_fraction=0.0, model.renderer.initial_density=0.1]
  f0_d0.3: [data.occ_label_fraction=0.0, model.renderer.initial_density=0.3]
  f1_d0: [data.occ_label_fraction=1.0, model.renderer.initial_density=0.0]
  f1_d0.01: [data.occ_label_fraction=1.0, model.renderer.initial_density=0.01]
  f1_d0.3: [data.occ_label_fraction=1.0, model.renderer.initial_density=0.3]
  f0.05_d0: [data.occ_label_fraction=0.05, model.renderer.initial_density=0.0]
  f0.05_d0.3: [data.occ_label_fraction=0.05, model.renderer.initial_density=0.3]
