# Training 3D labels built as Occ3D builds its ground truth (docs/FORMAT.md, "Accumulated training labels"): the
# LiDAR 2D labels of each sample's cameras and of 6 neighbouring poses accumulated and voxelized, so occluded and
# unscanned voxels are unlabelled and movables seen from other poses are dropped; validation on the exact labels.
# The synthetic benchmark with neighbour labels lives in its own folder. Use after a base config:
#   python -m h3o.fit --conf conf/synthetic.yaml --conf conf/experiments/accumulated_labels.yaml
name: accumulated_labels
data:
  root: data/synthetic_cpu_nb6
  synthetic: {neighbours: 6}
  train_occ: accumulated
  accumulate_poses: 6
