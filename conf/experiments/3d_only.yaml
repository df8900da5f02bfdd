# Ablation: occupancy loss only (no rendered 2D supervision). Use after a base config:
#   python -m h3o.fit --conf conf/synthetic.yaml --conf conf/experiments/3d_only.yaml
name: 3d_only
model:
  aux: {depth: null, semantics: null, normals: null}
