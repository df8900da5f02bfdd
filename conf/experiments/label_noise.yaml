# The synthetic benchmark with corrupted training 3D labels (validation labels stay exact).
name: synthetic_label_noise
data:
  root: data/synthetic_cpu_noise
  synthetic: {label_noise: 0.5}
