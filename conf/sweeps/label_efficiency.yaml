# Label efficiency: how much of the full-label mIoU do the rendered 2D labels keep as the 3D labels
# get scarce? 3D-label fraction {0, 0.05, 0.2, 1} x {3D only (not at 0), all three heads with the
# LiDAR-projected 2D semantics, all three heads with dense segmenter-like 2D semantics}, and the same
# three at fraction 1 on noisy training 3D labels (conf/experiments/label_noise.yaml), and the LiDAR heads
# arms at 0.05 and 0.2 with half of every batch 3D-labelled (data.occ_labelled_share: 0.5), at batch 2 and at
# batch 4 (the 3D-only arm's two 3D-labelled samples in every update plus two without); 18 variants x 3
# seeds. A 3D-only run draws its batches from its 3D-labelled scenes, so every arm makes 256 updates. The
# kept scenes of a fraction are the same for every seed and variant (occ_label_seed 0); validation labels
# are complete and exact.
#   python -m h3o.sweep conf/sweeps/label_efficiency.yaml [--dry-run] [--out DIR] [--seeds 0] [--set key=value]
# Sized to about 6 minutes a run on 2 idle cores: the demo config (conf/synthetic.yaml, 128 scenes) at
# 4 epochs (256 steps) in whatever precision trainer.precision: auto picks, with the rendered depth
# pulled to the first LiDAR voxel along each ray (conf/experiments/depth_voxel_entry.yaml, docs/SWEEPS.md).
name: label_efficiency
description: >
  3D-label fraction (0 / 0.05 / 0.2 / 1) x (3D only / all heads, LiDAR 2D semantics / all heads,
  dense 2D semantics) on the synthetic benchmark (the CPU demo, conf/synthetic.yaml, at 4 epochs).
base: [conf/synthetic.yaml, conf/experiments/depth_voxel_entry.yaml]  # 3d_only.yaml after it drops the head
overrides:
  - model.backbone.stride=8  # every run of this sweep read stride-8 image features
  - optim.lr=2.0e-3  # and trained at peak rate 2e-3
  - model.class_weight_power=1.0  # with the class weights at full strength
  - trainer.max_epochs=4
  - trainer.check_val_every_n_epoch=4
  - trainer.log_every_n_steps=8
  - trainer.progress_bar=false
seeds: [0, 1, 2]
out_dir: runs/sweeps/label_efficiency
variants:
  f0_lidar2d: [data.occ_label_fraction=0.0]
  f0_dense2d:
    conf: [conf/experiments/dense_semantics.yaml]
    overrides: [data.occ_label_fraction=0.0]
  f0.05_3d_only:
    conf: [conf/experiments/3d_only.yaml]
    overrides: [data.occ_label_fraction=0.05]
  f0.05_lidar2d: [data.occ_label_fraction=0.05]
  f0.05_dense2d:
    conf: [conf/experiments/dense_semantics.yaml]
    overrides: [data.occ_label_fraction=0.05]
  # the heads arm with half of every batch from the 3D-labelled scenes (data.occ_labelled_share): the
  # 3D-only arm's batches all carry 3D labels, the plain heads arms' about as often as the fraction says
  f0.05_lidar2d_mix:
    overrides: [data.occ_label_fraction=0.05, data.occ_labelled_share=0.5]
  # the heads arm with the 3D-only arm's 3D labels in every update plus as many samples without: batches
  # of 4, two of them 3D-labelled, for 8 epochs (256 updates; each update costs about twice as much)
  f0.05_lidar2d_b4:
    overrides: [data.occ_label_fraction=0.05, data.occ_labelled_share=0.5, data.batch_size=4,
                trainer.max_epochs=8, trainer.check_val_every_n_epoch=8]
  f0.2_3d_only:
    conf: [conf/experiments/3d_only.yaml]
    overrides: [data.occ_label_fraction=0.2]
  f0.2_lidar2d: [data.occ_label_fraction=0.2]
  f0.2_dense2d:
    conf: [conf/experiments/dense_semantics.yaml]
    overrides: [data.occ_label_fraction=0.2]
  f0.2_lidar2d_mix:
    overrides: [data.occ_label_fraction=0.2, data.occ_labelled_share=0.5]
  f0.2_lidar2d_b4:
    overrides: [data.occ_label_fraction=0.2, data.occ_labelled_share=0.5, data.batch_size=4,
                trainer.max_epochs=8, trainer.check_val_every_n_epoch=8]
  f1_3d_only:
    conf: [conf/experiments/3d_only.yaml]
  f1_lidar2d: []
  f1_dense2d:
    conf: [conf/experiments/dense_semantics.yaml]
  noisy_3d_only:
    conf: [conf/experiments/3d_only.yaml, conf/experiments/label_noise.yaml]
  noisy_lidar2d:
    conf: [conf/experiments/label_noise.yaml]
  noisy_dense2d:
    conf: [conf/experiments/dense_semantics.yaml, conf/experiments/label_noise.yaml]
# Paired by seed and written into the docs by --publish (h3o.sweeps.findings); the targets are the
# rendered supervision's: heads >= +2 mIoU over 3D only at 0.05 and 0.2, >= +1.5 under noisy labels,
# no loss with complete clean labels, dense 2D semantics at least as good as LiDAR ones without 3D
# labels, 2D labels alone >= 40 % of the full-label mIoU.
findings:
  - {gain: f0.05_lidar2d, over: f0.05_3d_only, target: 2, label: "fraction 0.05: all heads with LiDAR 2D semantics over 3D only"}
  - {gain: f0.05_dense2d, over: f0.05_3d_only, target: 2, label: "fraction 0.05: all heads with dense 2D semantics over 3D only"}
  - {gain: f0.05_lidar2d, over: f0.05_3d_only, metric: rayiou, label: "fraction 0.05: the same in RayIoU (LiDAR 2D semantics)"}
  - {gain: f0.05_lidar2d_mix, over: f0.05_3d_only, target: 2, label: "fraction 0.05: all heads (LiDAR), half of every batch 3D-labelled, over 3D only"}
  - {gain: f0.05_lidar2d_b4, over: f0.05_3d_only, target: 2, label: "fraction 0.05: all heads (LiDAR), batches of 4 with the 3D-only arm's two 3D-labelled samples, over 3D only"}
  - {gain: f0.05_lidar2d_b4, over: f0.05_3d_only, metric: rayiou, label: "fraction 0.05: the same in RayIoU (batches of 4)"}
  - {gain: f0.2_lidar2d, over: f0.2_3d_only, target: 2, label: "fraction 0.2: all heads with LiDAR 2D semantics over 3D only"}
  - {gain: f0.2_dense2d, over: f0.2_3d_only, target: 2, label: "fraction 0.2: all heads with dense 2D semantics over 3D only"}
  - {gain: f0.2_lidar2d, over: f0.2_3d_only, metric: rayiou, label: "fraction 0.2: the same in RayIoU (LiDAR 2D semantics)"}
  - {gain: f0.2_lidar2d_mix, over: f0.2_3d_only, target: 2, label: "fraction 0.2: all heads (LiDAR), half of every batch 3D-labelled, over 3D only"}
  - {gain: f0.2_lidar2d_b4, over: f0.2_3d_only, target: 2, label: "fraction 0.2: all heads (LiDAR), batches of 4 with the 3D-only arm's two 3D-labelled samples, over 3D only"}
  - {gain: f0.2_lidar2d_b4, over: f0.2_3d_only, metric: rayiou, label: "fraction 0.2: the same in RayIoU (batches of 4)"}
  - {gain: noisy_lidar2d, over: noisy_3d_only, target: 1.5, label: "noisy 3D labels: all heads with LiDAR 2D semantics over 3D only"}
  - {gain: noisy_lidar2d, over: noisy_3d_only, metric: rayiou, label: "noisy 3D labels: the same in RayIoU (LiDAR 2D semantics)"}
  - {gain: noisy_dense2d, over: noisy_3d_only, target: 1.5, label: "noisy 3D labels: all heads with dense 2D semantics over 3D only"}
  - {gain: noisy_3d_only, over: f1_3d_only, label: "what the label noise costs 3D only (noisy against clean 3D labels, no rendered head)"}
  - {gain: f1_lidar2d, over: f1_3d_only, target: 0, label: "complete clean 3D labels: all heads with LiDAR 2D semantics over 3D only"}
  - {gain: f1_lidar2d, over: f1_3d_only, metric: rayiou, label: "complete clean 3D labels: the same in RayIoU (LiDAR 2D semantics)"}
  - {gain: f1_dense2d, over: f1_3d_only, target: 0, label: "complete clean 3D labels: all heads with dense 2D semantics over 3D only"}
  - {gain: f0_dense2d, over: f0_lidar2d, target: 0, label: "no 3D label: dense 2D semantics over LiDAR ones"}
  - {share: f0_lidar2d, of: f1_lidar2d, target: 40, label: "no 3D label, LiDAR 2D semantics: share of the same supervision with every 3D label"}
  - {share: f0_dense2d, of: f1_dense2d, target: 40, label: "no 3D label, dense 2D semantics: share of the same supervision with every 3D label"}
  - {share: f0.2_lidar2d, of: f1_lidar2d, label: "20 % of the 3D labels with every 2D label (LiDAR): share of the full-label mIoU"}
  - {share: f0.05_3d_only, of: f1_3d_only, label: "5 % of the 3D labels alone: share of the full-label mIoU"}
  - {share: f0.2_3d_only, of: f1_3d_only, label: "20 % of the 3D labels alone: share of the full-label mIoU"}
