# The `lite` model for embedded use: ResNet18 backbone, 32 channels, one residual 3D block.
# Apply on top of conf/occ3d_nuscenes.yaml (about a quarter of the paper model's MACs at 6 x 352x704, 200x200x16; python -m h3o.bench).
name: occ3d_lite
model:
  backbone: {name: resnet18, out_indices: [2, 3, 4], channels: 32, stride: 16}
  occ_head: {channels: 32, num_blocks: 1}
