# A small model that trains in minutes on a 2-core CPU (no image features: use_rgb false).
model:
  dim: 32
  layers: 1
  heads: 2
  use_rgb: false
data:
  stores:
    - {path: stores/synthetic, weight: 1.0, split: train}
  clip_len: 10
  stride: 5
  num_workers: 0
train:
  batch_size: 8
  epochs: 5
  lr: 3.0e-3
  device: cpu
  out: runs/cpu_small
  log_every: 10
