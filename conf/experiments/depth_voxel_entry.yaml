# The rendered depth is pulled to where each ray first enters a voxel holding one of the sample's
# LiDAR points (docs/MODEL.md, model.aux.depth.target). Use after a base config:
#   python -m h3o.fit --conf conf/synthetic.yaml --conf conf/experiments/depth_voxel_entry.yaml
name: depth_voxel_entry
model:
  aux:
    depth: {target: voxel_entry}
