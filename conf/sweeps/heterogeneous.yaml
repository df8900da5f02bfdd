# Heterogeneous supervision, the regimes the paper is about: do rendered 2D labels help when the 3D
# labels are scarce or poor? (paper, Occ3D-nuScenes: 3D only 26.04 -> all heads 28.45 mIoU)
# Three 3D-label regimes x {3D only, all three heads}: a 0.2 budget (20 % of the training scenes keep
# their 3D labels, all keep their 2D labels; the same kept scenes for every seed and variant,
# occ_label_seed 0), corrupted labels (label_noise 0.5, its own generated copy of the same scenes) and
# complete clean labels; plus the paper's own renderer design (density and 2D semantics from separate
# heads on the features) in the budget regime, against the demo's (both from the occupancy logits).
# Validation labels are complete and exact in every regime.
#   python -m h3o.sweep conf/sweeps/heterogeneous.yaml [--dry-run] [--out DIR] [--seeds 0] [--set key=value]
# Sized to about 5 minutes a run on 2 idle cores: the demo config (conf/synthetic.yaml, 128 scenes)
# with 8 epochs (512 steps) instead of the demo's 16. 7 variants x 3 seeds = 21 runs (plus generating
# the noisy copy once); `--seeds 0` first gives one point of every variant.
name: heterogeneous
description: >
  3D-label regimes (0.2 budget / label noise 0.5 / complete) x (3D only / all three 2D heads) on the
  synthetic benchmark (the CPU demo, conf/synthetic.yaml, at 8 epochs).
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
out_dir: runs/sweeps/heterogeneous
variants:
  budget0.2_3d_only:
    conf: [conf/experiments/occ_budget_0.2.yaml, conf/experiments/3d_only.yaml]
  budget0.2_all:
    conf: [conf/experiments/occ_budget_0.2.yaml]
  noisy_3d_only:
    conf: [conf/experiments/label_noise.yaml, conf/experiments/3d_only.yaml]
  noisy_all:
    conf: [conf/experiments/label_noise.yaml]
  full_3d_only:
    conf: [conf/experiments/3d_only.yaml]
  full_all: []
  budget0.2_all_paper_heads:
    conf: [conf/experiments/occ_budget_0.2.yaml, conf/experiments/paper_heads.yaml]
