# Ray step size of the volume renderer (paper, Occ3D-nuScenes: 0.5 / 1.0 / 2.0 x voxel -> 28.45 / 26.57 / 24.21 mIoU)
#   python -m h3o.sweep conf/sweeps/step_ablation.yaml [--dry-run] [--out DIR] [--seeds 0] [--set key=value]
# Sized for the CPU preset: 3 variants x 3 seeds, each ~5-6 min on 2 cores.
name: step_ablation
description: >
  Ray step of the renderer (all three 2D heads) on the synthetic benchmark (CPU preset: 32 train / 8 val
  scenes, 64x112 images, 16-channel ResNet18 H3O, 4 epochs).
base: [conf/synthetic.yaml]
overrides:
  - data.root=data/sweep_cpu
  - data.synthetic.train=32
  - data.synthetic.val=8
  - data.synthetic.image_size=[64,112]
  - data.synthetic.label_size=[32,56]
  - data.num_workers=0
  - model.backbone.channels=16
  - model.occ_head.channels=16
  - model.renderer.rays_per_sample=1024
  - trainer.max_epochs=4
  - trainer.check_val_every_n_epoch=4
  - trainer.log_every_n_steps=8
  - trainer.progress_bar=false
seeds: [0, 1, 2]
out_dir: runs/sweeps/step_ablation
variants:
  step_0.5x: [model.renderer.step_ratio=0.5]
  step_1x:
    conf: [conf/experiments/step_1x.yaml]
  step_2x:
    conf: [conf/experiments/step_2x.yaml]
