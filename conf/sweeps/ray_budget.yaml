# Ray budget: how many rays a training step renders per sample, where the 2D labels matter and where
# they do not: model.renderer.rays_per_sample {1024, 4096, 0 = every supervised pixel (the paper)} x
# 3D-label fraction {0, 0.05, 1}, all three heads with the LiDAR-projected 2D semantics, 3 seeds.
#   python -m h3o.sweep conf/sweeps/ray_budget.yaml [--dry-run] [--seeds 0]
# The demo config (conf/synthetic.yaml) at 4 epochs (256 updates) in whatever precision
# trainer.precision: auto picks, rendered depth pulled to the first LiDAR-surface voxel along each ray.
name: ray_budget
description: >
  rays per sample (1024 / 4096 / every supervised pixel) x 3D-label fraction (0 / 0.05 / 1), all three
  heads with LiDAR 2D semantics, on the synthetic benchmark (the CPU demo, conf/synthetic.yaml, at 4 epochs).
base: [conf/synthetic.yaml, conf/experiments/depth_voxel_entry.yaml]
overrides:
  - model.backbone.stride=8  # every run of this sweep read stride-8 image features
  - optim.lr=2.0e-3  # and trained at peak rate 2e-3
  - model.class_weight_power=1.0  # with the class weights at full strength
  - trainer.max_epochs=4
  - trainer.check_val_every_n_epoch=4
  - trainer.log_every_n_steps=8
  - trainer.progress_bar=false
  - model.renderer.initial_density=0.0  # the start these runs trained from (PyTorch's initialisation)
seeds: [0, 1, 2]
out_dir: runs/sweeps/ray_budget
variants:
  f1_r1024: [data.occ_label_fraction=1.0, model.renderer.rays_per_sample=1024]
  f0_r1024: [data.occ_label_fraction=0.0, model.renderer.rays_per_sample=1024]
  f0.05_r1024: [data.occ_label_fraction=0.05, model.renderer.rays_per_sample=1024]
  f1_r4096: [data.occ_label_fraction=1.0, model.renderer.rays_per_sample=4096]
  f0_r4096: [data.occ_label_fraction=0.0, model.renderer.rays_per_sample=4096]
  f0.05_r4096: [data.occ_label_fraction=0.05, model.renderer.rays_per_sample=4096]
  f1_rall: [data.occ_label_fraction=1.0, model.renderer.rays_per_sample=0]
  f0_rall: [data.occ_label_fraction=0.0, model.renderer.rays_per_sample=0]
  f0.05_rall: [data.occ_label_fraction=0.05, model.renderer.rays_per_sample=0]
