# The paper's motivating case: do rendered 2D labels help when the 3D labels are poor?
# 3D only vs all heads, trained on clean vs corrupted (label_noise 0.5) 3D labels; validation labels
# are exact in both datasets (same scenes, same seeds).
#   python -m h3o.sweep conf/sweeps/label_noise.yaml [--dry-run] [--out DIR] [--seeds 0] [--set key=value]
# Sized for the CPU preset: 4 variants x 2 seeds, each ~5-6 min on 2 cores (plus generating the noisy copy).
name: label_noise
description: >
  Clean vs corrupted training 3D labels, 3D-only vs all 2D heads (CPU preset: 32 train / 8 val scenes,
  64x112 images, 16-channel ResNet18 H3O, 4 epochs).
base: [conf/synthetic.yaml]
overrides:
  - data.root=data/sweep_cpu
  - data.synthetic.train=32
  - data.synthetic.val=8
  - data.synthetic.image_size=[64,112]
  - data.synthetic.label_size=[32,56]
  - data.num_workers=0
  - model.backbone.channels=16
  - model.occ_head.channels=16
  - model.renderer.rays_per_sample=1024
  - trainer.max_epochs=4
  - trainer.check_val_every_n_epoch=4
  - trainer.log_every_n_steps=8
  - trainer.progress_bar=false
seeds: [0, 1]
out_dir: runs/sweeps/label_noise
variants:
  clean_3d_only:
    conf: [conf/experiments/3d_only.yaml]
  clean_all: []
  noisy_3d_only:
    conf: [conf/experiments/label_noise.yaml, conf/experiments/3d_only.yaml]
    overrides: [data.root=data/sweep_cpu_noise]
  noisy_all:
    conf: [conf/experiments/label_noise.yaml]
    overrides: [data.root=data/sweep_cpu_noise]
