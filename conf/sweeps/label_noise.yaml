# The paper's motivating case: do rendered 2D labels help when the 3D labels are poor?
# 3D only vs all heads, trained on clean vs corrupted (label_noise 0.5) 3D labels; validation labels
# are exact in both datasets (same scenes, same seeds).
#   python -m h3o.sweep conf/sweeps/label_noise.yaml [--dry-run] [--out DIR] [--seeds 0] [--set key=value]
# Sized to about 5 minutes a run on 2 idle cores: the CPU demo config at 8 epochs instead of 14: 4 variants x 3 seeds
# (plus generating the noisy copy).
name: label_noise
description: >
  Clean vs corrupted training 3D labels, 3D-only vs all 2D heads (the CPU demo:
  conf/synthetic.yaml, 128 train / 16 val scenes at 96x176, ResNet18 with 32 channels, 8 epochs).
base: [conf/synthetic.yaml]
overrides:
  - trainer.max_epochs=8
  - trainer.check_val_every_n_epoch=8
  - trainer.log_every_n_steps=8
  - trainer.progress_bar=false
seeds: [0, 1, 2]
out_dir: runs/sweeps/label_noise
variants:
  clean_3d_only:
    conf: [conf/experiments/3d_only.yaml]
  clean_all: []
  noisy_3d_only:
    conf: [conf/experiments/label_noise.yaml, conf/experiments/3d_only.yaml]
    overrides: [data.root=data/synthetic_cpu_noise]
  noisy_all:
    conf: [conf/experiments/label_noise.yaml]
    overrides: [data.root=data/synthetic_cpu_noise]
