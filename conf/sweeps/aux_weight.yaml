# Does a larger weight on the rendered 2D terms help where the 3D labels are scarce or poor?
# The paper weights each 2D term 0.05 (the demo too). In the 0.2-budget regime about two batches in
# three carry no 3D label at all, and those steps are driven by the 2D terms alone at that weight;
# how much of the gradient on the occupancy features each term carries: python -m h3o.diagnostics.
# Weight 0.25 for each of depth, semantics and normals (5x; the distortion weight stays 0.005), in the
# budget and noisy regimes of conf/sweeps/heterogeneous.yaml, whose 3D-only and weight-0.05 runs are
# the baselines (same base, overrides and seeds).
#   python -m h3o.sweep conf/sweeps/aux_weight.yaml [--dry-run] [--seeds 0]
# 2 variants x 3 seeds = 6 runs, about 5 minutes each on 2 idle cores.
name: aux_weight
description: >
  Weight 0.25 (5x the paper's 0.05) on each rendered 2D term, in the 0.2-budget and noisy regimes of
  the heterogeneous sweep (the CPU demo, conf/synthetic.yaml, at 8 epochs).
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
out_dir: runs/sweeps/aux_weight
variants:
  budget0.2_all_w0.25:
    conf: [conf/experiments/occ_budget_0.2.yaml]
    overrides: [model.aux.depth.weight=0.25, model.aux.semantics.weight=0.25, model.aux.normals.weight=0.25]
  noisy_all_w0.25:
    conf: [conf/experiments/label_noise.yaml]
    overrides: [model.aux.depth.weight=0.25, model.aux.semantics.weight=0.25, model.aux.normals.weight=0.25]
