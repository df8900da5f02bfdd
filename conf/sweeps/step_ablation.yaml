# Ray step size of the volume renderer (paper, Occ3D-nuScenes: 0.5 / 1.0 / 2.0 x voxel -> 28.45 / 26.57 / 24.21 mIoU)
#   python -m h3o.sweep conf/sweeps/step_ablation.yaml [--dry-run] [--out DIR] [--seeds 0] [--set key=value]
# Sized for the CPU demo config (its recipe: 12 epochs, bf16, one validation at the end): 3 variants x 3 seeds;
# the time per run is the demo's (target <= 6 min on 2 idle cores; to be measured, docs/SWEEPS.md).
name: step_ablation
description: >
  Ray step of the renderer (all three 2D heads) on the synthetic benchmark (the CPU demo:
  conf/synthetic.yaml, 64 train / 16 val scenes at 96x176, ResNet18 with 32 channels, 12 epochs).
base: [conf/synthetic.yaml]
overrides:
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
