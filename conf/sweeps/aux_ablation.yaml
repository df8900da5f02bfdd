# Which 2D supervision helps? (paper, Occ3D-nuScenes: 3D only 26.04 mIoU, 3D + depth/semantics/normals 28.45)
#   python -m h3o.sweep conf/sweeps/aux_ablation.yaml [--dry-run] [--out DIR] [--seeds 0] [--set key=value]
# The CPU demo config at 8 epochs instead of its 16 (bf16) / 5 (fp32): 5 variants x 3 seeds.
name: aux_ablation
description: >
  Auxiliary rendered supervision on the synthetic benchmark (the CPU demo:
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
out_dir: runs/sweeps/aux_ablation
variants:
  3d_only:
    conf: [conf/experiments/3d_only.yaml]
  depth: [model.aux.semantics=null, model.aux.normals=null]
  semantics: [model.aux.depth=null, model.aux.normals=null]
  normals: [model.aux.depth=null, model.aux.semantics=null]
  all: []
