# Neighbouring views in RenderOcc's ablation form (its Table III), 2D labels only: dense 2D semantics
# alone -> + rendered depth -> + rays from K = 2 and 6 neighbouring poses -> + the class-balanced draw
# (against the uniform and the most-labelled-first draws at K = 6); then the K = 6 setting with the
# balanced draw at 3D-label fractions 0.2 and 1 against the same without neighbours. All on the
# synthetic benchmark with 6 neighbour views per sample (conf/experiments/neighbour_views.yaml's
# folder; K = 0 arms ignore them), 3 seeds.
#   python -m h3o.sweep conf/sweeps/neighbour_views.yaml [--dry-run] [--seeds 0] [--publish]
# The demo config at 4 epochs (256 updates), rays drawn from one budget of 1024 per sample over all views,
# the volume read voxel by voxel (model.renderer.interpolation=nearest); the *_trilinear arms read it
# trilinearly (the dataclass default) for the comparison; the *_vox arms teach each ray its entry voxel's
# majority class (model.aux.semantics_dense.target=voxel_entry, docs/MODEL.md), without 3D labels.
name: neighbour_views
description: >
  2D-only: semantics / + depth / + neighbours K=2, 6 / + balanced draw (against uniform, most_labelled);
  K=6 + balanced at 3D-label fractions 0.2 and 1 against K=0; synthetic benchmark with neighbour
  labels, demo config at 4 epochs.
base: [conf/synthetic.yaml, conf/experiments/depth_voxel_entry.yaml, conf/experiments/dense_semantics.yaml,
       conf/experiments/neighbour_views.yaml]
overrides:
  - model.backbone.stride=8  # every run of this sweep read stride-8 image features
  - optim.lr=2.0e-3  # and trained at peak rate 2e-3
  - model.class_weight_power=1.0  # with the class weights at full strength
  - trainer.max_epochs=4
  - trainer.check_val_every_n_epoch=4
  - trainer.log_every_n_steps=8
  - trainer.progress_bar=false
  - model.renderer.interpolation=nearest
seeds: [0, 1, 2]
out_dir: runs/sweeps/neighbour_views
plot: true  # --publish also draws docs/img/neighbour_views.png
variants:
  f0_sem: [data.occ_label_fraction=0.0, data.neighbour_views=0, model.aux.depth=null, model.aux.normals=null]
  f0_sem_depth: [data.occ_label_fraction=0.0, data.neighbour_views=0, model.aux.normals=null]
  f0_sem_depth_nb2: [data.occ_label_fraction=0.0, data.neighbour_views=2, model.aux.normals=null]
  f0_sem_depth_nb6: [data.occ_label_fraction=0.0, data.neighbour_views=6, model.aux.normals=null]
  f0_sem_depth_nb6_bal: [data.occ_label_fraction=0.0, data.neighbour_views=6, model.aux.normals=null,
                         model.renderer.ray_draw=balanced]
  f0_sem_depth_nb6_uniform: [data.occ_label_fraction=0.0, data.neighbour_views=6, model.aux.normals=null,
                             model.renderer.ray_draw=uniform]
  f0_sem_depth_nb6_most: [data.occ_label_fraction=0.0, data.neighbour_views=6, model.aux.normals=null,
                          model.renderer.ray_draw=most_labelled]
  f0.2_nb0: [data.occ_label_fraction=0.2, data.neighbour_views=0]
  f0.2_nb6_bal: [data.occ_label_fraction=0.2, data.neighbour_views=6, model.renderer.ray_draw=balanced]
  f1_nb0: [data.occ_label_fraction=1.0, data.neighbour_views=0]
  f1_nb6_bal: [data.occ_label_fraction=1.0, data.neighbour_views=6, model.renderer.ray_draw=balanced]
  f0_sem_depth_trilinear: [data.occ_label_fraction=0.0, data.neighbour_views=0, model.aux.normals=null,
                           model.renderer.interpolation=trilinear]
  f0_sem_depth_vox: [data.occ_label_fraction=0.0, data.neighbour_views=0, model.aux.normals=null,
                     model.aux.semantics_dense.target=voxel_entry]
  f0_sem_depth_nb6_vox: [data.occ_label_fraction=0.0, data.neighbour_views=6, model.aux.normals=null,
                         model.aux.semantics_dense.target=voxel_entry]
  f1_nb0_trilinear: [data.occ_label_fraction=1.0, data.neighbour_views=0, model.renderer.interpolation=trilinear]
# Paired by seed and written into the docs by --publish (h3o.sweeps.findings); the targets: neighbour
# rays >= +2 mIoU without 3D labels and >= +1 at fraction 0.2, 2D labels alone >= 60 % of the
# full-label mIoU.
findings:
  - {gain: f0_sem_depth, over: f0_sem_depth_trilinear, label: "no 3D label (semantics and depth): nearest-voxel reads over trilinear ones"}
  - {gain: f0_sem_depth, over: f0_sem_depth_trilinear, metric: fscore, label: "the same in F-score"}
  - {gain: f0_sem_depth, over: f0_sem_depth_trilinear, metric: rayiou, label: "the same in RayIoU"}
  - {gain: f1_nb0, over: f1_nb0_trilinear, label: "every 3D label (all heads): nearest-voxel reads over trilinear ones"}
  - {gain: f1_nb0, over: f1_nb0_trilinear, metric: rayiou, label: "the same in RayIoU"}
  - {share: f0_sem_depth, of: f1_nb0, label: "no 3D label, no neighbour (semantics and depth): share of the full-label mIoU (every 3D label, all heads)"}
  - {share: f0_sem_depth_trilinear, of: f1_nb0_trilinear, label: "the same, both read trilinearly"}
  - {gain: f0_sem_depth, over: f0_sem, label: "no 3D label: + rendered depth"}
  - {gain: f0_sem_depth_nb2, over: f0_sem_depth, label: "no 3D label: + 2 neighbouring views"}
  - {gain: f0_sem_depth_nb6, over: f0_sem_depth, target: 2, label: "no 3D label: + 6 neighbouring views"}
  - {gain: f0_sem_depth_nb6_bal, over: f0_sem_depth_nb6, label: "no 3D label: + the class-balanced draw"}
  - {gain: f0_sem_depth_nb6_bal, over: f0_sem_depth_nb6_uniform, label: "no 3D label, 6 views: the class-balanced draw over the uniform one"}
  - {gain: f0_sem_depth_nb6_bal, over: f0_sem_depth_nb6_most, label: "no 3D label, 6 views: the class-balanced draw over the most-labelled-first one"}
  - {gain: f0.2_nb6_bal, over: f0.2_nb0, target: 1, label: "fraction 0.2: 6 neighbouring views and the balanced draw"}
  - {gain: f1_nb6_bal, over: f1_nb0, label: "every 3D label: 6 neighbouring views and the balanced draw"}
  - {share: f0_sem_depth_nb6_bal, of: f1_nb6_bal, target: 60, label: "no 3D label, 6 views and the balanced draw: share of the full-label mIoU (every 3D label, all heads, 6 views, balanced)"}
  - {gain: f0_sem_depth_vox, over: f0_sem_depth, label: "no 3D label: each ray taught its entry voxel's majority class (semantics_dense.target voxel_entry)"}
  - {gain: f0_sem_depth_vox, over: f0_sem_depth, metric: rayiou, label: "the same in RayIoU"}
  - {gain: f0_sem_depth_nb6_vox, over: f0_sem_depth_nb6, label: "no 3D label, 6 views: the same"}
  - {gain: f0_sem_depth_nb6_vox, over: f0_sem_depth_nb6, metric: rayiou, label: "the same in RayIoU"}
  - {gain: f0_sem_depth_nb6_vox, over: f0_sem_depth, label: "no 3D label: 6 neighbouring views and entry-voxel classes together"}
  - {share: f0_sem_depth_vox, of: f1_nb0, target: 60, label: "no 3D label, entry-voxel classes: share of the full-label mIoU (every 3D label, all heads)"}
  - {share: f0_sem_depth_nb6_vox, of: f1_nb0, target: 60, label: "no 3D label, 6 views, entry-voxel classes: share of the full-label mIoU (every 3D label, all heads)"}
