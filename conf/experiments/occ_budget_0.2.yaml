# 3D-label budget: only 20 % of the training scenes keep their 3D labels (a seeded choice, the same
# for every seed of a sweep and written to the run folder as occ_label_tokens.txt); every scene keeps
# its 2D labels and validation stays fully labelled. Use after a base config:
#   python -m h3o.fit --conf conf/synthetic.yaml --conf conf/experiments/occ_budget_0.2.yaml
name: occ_budget_0.2
data:
  occ_label_fraction: 0.2
  occ_label_seed: 0
