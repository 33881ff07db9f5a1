# The HOPE paper's setting: T = 10, d = 64, L = 2, 4 heads, AdamW 3e-3, batch 128, 20 epochs.
# Store paths are placeholders: point them at your converted stores (or use data.mixture).
# Pressure units must agree across pressure-labelled stores: OpenTouch is 'relative' unless it
# was converted with --kpa-scale; contact-only stores (DexYCB, ARCTIC) mix with either.
model:
  dim: 64
  layers: 2
  heads: 4
  patch_dim: 768          # DINOv3 ViT-B/16
  use_rgb: true
  use_pose: true
  use_temporal: true
data:
  stores:
    - {path: stores/pvdb, weight: 0.5, split: train}
    - {path: stores/dexycb, weight: 0.25, split: train}
    - {path: stores/arctic, weight: 0.25, split: train}
  clip_len: 10
  stride: 5
  mano_dir: null          # else HOPE_MANO_DIR
  backbone_id: dinov3-vitb16
  backbone_weights: null  # a local DINOv3 folder, used only where no cached features exist
  allow_mixed_units: false
  num_workers: 4
train:
  batch_size: 128
  epochs: 20
  lr: 3.0e-3
  weight_decay: 0.01
  lambda_c: 1.0
  lambda_p: 1.0
  device: auto
  bf16: true
  out: runs/paper
  log_every: 50
  save_every: 1000
