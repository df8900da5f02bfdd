# 2D labels only (RenderOcc's setting): no training sample keeps its 3D labels. Every base config starts the
# volume at model.renderer.initial_density 0.3 /m (not the untrained fog) and keeps model.aux.depth.free_rays,
# the only evidence here that a voxel is free. Use after a base config:
#   python -m h3o.fit --conf conf/synthetic.yaml --conf conf/experiments/2d_only.yaml
name: 2d_only
data:
  occ_label_fraction: 0.0
model:
  aux:
    depth: {target: voxel_entry}  # the rendered depth ends where the Occ3D surface voxels would end it
