# Ablation: ray step 1.0 x voxel size (paper: 26.57 mIoU vs 28.45 at 0.5 x).
name: step_1x
model:
  renderer: {step_ratio: 1.0}
