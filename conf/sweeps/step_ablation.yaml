# Ray step size of the volume renderer (paper, Occ3D-nuScenes: 0.5 / 1.0 / 2.0 x voxel -> 28.45 / 26.57 / 24.21 mIoU)
#   python -m h3o.sweep conf/sweeps/step_ablation.yaml [--dry-run] [--out DIR] [--seeds 0] [--set key=value]
# Sized to about 5 minutes a run on 2 idle cores: the CPU demo config (conf/synthetic.yaml, 128 scenes)
# at 8 epochs instead of 14, as conf/sweeps/heterogeneous.yaml; 3 variants x 3 seeds.
name: step_ablation
description: >
  Ray step of the renderer (all three 2D heads) on the synthetic benchmark (the CPU demo:
  conf/synthetic.yaml, 128 train / 16 val scenes at 96x176, ResNet18 with 32 channels, 8 epochs).
base: [conf/synthetic.yaml]
overrides:
  - model.backbone.stride=8  # every run of this sweep read stride-8 image features
  - optim.lr=2.0e-3  # and trained at peak rate 2e-3
  - model.class_weight_power=1.0  # with the class weights at full strength
  - trainer.max_epochs=8
  - trainer.check_val_every_n_epoch=8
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
