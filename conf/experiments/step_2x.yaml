# Ablation: ray step 2.0 x voxel size (paper: 24.21 mIoU).
name: step_2x
model:
  renderer: {step_ratio: 2.0}
