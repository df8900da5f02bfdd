# The semantic renderer trains from dense segmenter-like 2D maps (labels2d.npz semantics_dense)
# instead of the LiDAR-projected labels. Use after a base config:
#   python -m h3o.fit --conf conf/synthetic.yaml --conf conf/experiments/dense_semantics.yaml
name: dense_semantics
model:
  aux:
    semantics: null
    semantics_dense: {weight: 0.05, from_occupancy: true}
