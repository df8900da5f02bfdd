# Heterogeneous supervision, the regimes the paper is about: do rendered 2D labels help when the 3D
# labels are scarce or poor? (paper, Occ3D-nuScenes: 3D only 26.04 -> all heads 28.45 mIoU)
# Three 3D-label regimes x {3D only, all three heads}: complete clean labels, a 0.2 budget (20 % of the
# training scenes keep their 3D labels, all keep their 2D labels; the same kept scenes for every seed
# and variant, occ_label_seed 0) and corrupted labels (label_noise 0.5, its own generated copy of the
# same scenes). Validation labels are complete and exact in every regime.
#   python -m h3o.sweep conf/sweeps/heterogeneous.yaml [--dry-run] [--out DIR] [--seeds 0] [--set key=value]
# Sized for the CPU demo config (its recipe: 12 epochs, bf16, one validation at the end): 6 variants x
# 3 seeds (plus generating the noisy copy); the time per run is the demo's (target <= 6 min on 2 idle
# cores; measure on an idle machine before quoting it).
name: heterogeneous
description: >
  3D-label regimes (complete / 0.2 budget / label noise 0.5) x (3D only / all three 2D heads) on the
  synthetic benchmark (the CPU demo, conf/synthetic.yaml).
base: [conf/synthetic.yaml]
overrides:
  - trainer.log_every_n_steps=8
  - trainer.progress_bar=false
seeds: [0, 1, 2]
out_dir: runs/sweeps/heterogeneous
variants:
  full_3d_only:
    conf: [conf/experiments/3d_only.yaml]
  full_all: []
  budget0.2_3d_only:
    conf: [conf/experiments/occ_budget_0.2.yaml, conf/experiments/3d_only.yaml]
  budget0.2_all:
    conf: [conf/experiments/occ_budget_0.2.yaml]
  noisy_3d_only:
    conf: [conf/experiments/label_noise.yaml, conf/experiments/3d_only.yaml]
    overrides: [data.root=data/synthetic_cpu_noise]
  noisy_all:
    conf: [conf/experiments/label_noise.yaml]
    overrides: [data.root=data/synthetic_cpu_noise]
