# Which 2D supervision helps? (paper, Occ3D-nuScenes: 3D only 26.04 mIoU, 3D + depth/semantics/normals 28.45)
#   python -m h3o.sweep conf/sweeps/aux_ablation.yaml [--dry-run] [--out DIR] [--seeds 0] [--set key=value]
# Sized for the CPU preset: 5 variants x 2 seeds, each ~5-6 min on 2 cores (measured, docs/SWEEPS.md).
name: aux_ablation
description: >
  Auxiliary rendered supervision on the synthetic benchmark (CPU preset: 32 train / 8 val scenes,
  64x112 images, 16-channel ResNet18 H3O, 4 epochs).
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
seeds: [0, 1]
out_dir: runs/sweeps/aux_ablation
variants:
  3d_only:
    conf: [conf/experiments/3d_only.yaml]
  depth: [model.aux.semantics=null, model.aux.normals=null]
  semantics: [model.aux.depth=null, model.aux.normals=null]
  normals: [model.aux.depth=null, model.aux.semantics=null]
  all: []
