# Loss terms that put a LiDAR label where it belongs along its ray (docs/MODEL.md): point supervision of the
# occupancy logits along the label rays (model.aux.ray_points: free before the return, its class in the return's
# voxel), ray termination and line of sight (model.aux.termination), and 2D semantics that do not move the density
# (model.aux.semantics.geometry_grad: false). Without 3D labels, with 5 % and 20 % of them, with every one, and with
# training 3D labels accumulated from the LiDAR labels of 7 poses as Occ3D builds its ground truth
# (data.train_occ: accumulated; validation on the exact labels). Every arm makes 256 updates (4 epochs of the
# 128 scenes at batch 2; a 3D-only arm draws its batches from its 3D-labelled scenes), nearest-voxel reads.
#   python -m h3o.sweep conf/sweeps/ray_terms.yaml [--dry-run] [--seeds 0] [--publish]
name: ray_terms
description: >
  Point supervision along the label rays, ray termination and line of sight, and 2D semantics without the
  density gradient, on the synthetic benchmark (the CPU demo, conf/synthetic.yaml, at 4 epochs): without 3D
  labels, at 3D-label fractions 0.05 and 0.2, with every 3D label, and with accumulated (Occ3D-like) training
  3D labels.
base: [conf/synthetic.yaml, conf/experiments/depth_voxel_entry.yaml]
overrides:
  - trainer.max_epochs=4
  - trainer.check_val_every_n_epoch=4
  - trainer.log_every_n_steps=8
  - trainer.progress_bar=false
  - model.renderer.interpolation=nearest
seeds: [0, 1, 2]
out_dir: runs/sweeps/ray_terms
variants:
  f0_paper: [data.occ_label_fraction=0.0]
  f0_points: [data.occ_label_fraction=0.0, model.aux.ray_points.weight=0.05]
  f0_all: [data.occ_label_fraction=0.0, model.aux.ray_points.weight=0.05, model.aux.termination.weight=0.05,
           model.aux.semantics.geometry_grad=false]
  f1_3d_only:
    conf: [conf/experiments/3d_only.yaml]
  f1_paper: []
  f1_all: [model.aux.ray_points.weight=0.05, model.aux.termination.weight=0.05, model.aux.semantics.geometry_grad=false]
  acc_3d_only:
    conf: [conf/experiments/3d_only.yaml, conf/experiments/accumulated_labels.yaml]
  acc_paper:
    conf: [conf/experiments/accumulated_labels.yaml]
  acc_all:
    conf: [conf/experiments/accumulated_labels.yaml]
    overrides: [model.aux.ray_points.weight=0.05, model.aux.termination.weight=0.05, model.aux.semantics.geometry_grad=false]
  f0.05_3d_only:
    conf: [conf/experiments/3d_only.yaml]
    overrides: [data.occ_label_fraction=0.05]
  f0.05_all: [data.occ_label_fraction=0.05, data.occ_labelled_share=0.5, model.aux.ray_points.weight=0.05,
              model.aux.termination.weight=0.05, model.aux.semantics.geometry_grad=false]
  f0.2_3d_only:
    conf: [conf/experiments/3d_only.yaml]
    overrides: [data.occ_label_fraction=0.2]
  f0.2_all: [data.occ_label_fraction=0.2, data.occ_labelled_share=0.5, model.aux.ray_points.weight=0.05,
             model.aux.termination.weight=0.05, model.aux.semantics.geometry_grad=false]
findings:
  - {gain: f0_points, over: f0_paper, label: "no 3D label: + point supervision along the label rays"}
  - {gain: f0_all, over: f0_paper, label: "no 3D label: + points, termination and semantics without the density gradient"}
  - {share: f0_paper, of: f1_3d_only, label: "no 3D label, the paper's rendered terms: share of the full-label mIoU (3D only)"}
  - {share: f0_points, of: f1_3d_only, target: 70, label: "no 3D label, + point supervision: share of the full-label mIoU (3D only)"}
  - {share: f0_all, of: f1_3d_only, target: 70, label: "no 3D label, every term: share of the full-label mIoU (3D only)"}
  - {gain: f1_all, over: f1_3d_only, target: -0.3, label: "complete 3D labels: every term over 3D only"}
  - {gain: f1_paper, over: f1_3d_only, label: "complete 3D labels: the paper's rendered terms over 3D only"}
  - {gain: acc_all, over: acc_3d_only, target: 2, label: "accumulated 3D labels: every term over 3D only"}
  - {gain: acc_paper, over: acc_3d_only, label: "accumulated 3D labels: the paper's rendered terms over 3D only"}
  - {gain: f0.05_all, over: f0.05_3d_only, target: 3, label: "fraction 0.05: every term over 3D only"}
  - {gain: f0.2_all, over: f0.2_3d_only, target: 1.5, label: "fraction 0.2: every term over 3D only"}
