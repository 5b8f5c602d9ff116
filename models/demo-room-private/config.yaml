scene: demo-out/scene-room
base: models/base-small.safetensors
sensor:
- 240
- 180
blocks:
  window:
    events: 15120
    ms: null
  voxel:
    num_bins: 5
    normalize: e2vid
  unroll: 10
  sensor_filter: null
retrain:
  epochs: 10
  steps: 2000
  lr: 0.001
  batch_size: 2
  adv_weight: 1.0
  adv_start: 0.6
  adv_cuts: every
  rev_weight: 0.0
  rev_loss: sharpness
  key_weight: 0.0
  distance: l1ssim
  adv: true
  watermark: true
  watermark_std: 1.0
  split:
  - 2
  - 2
  reference_fraction: 0.7
  unroll: 10
  stride: null
  denoise_us: null
  crop: 64
  max_sequences: null
  init: random
  warmup_steps: 20
  schedule: cosine
  lr_min_ratio: 0.05
  grad_clip: 1.0
  seed: 1
  test_watermark_seed: null
  device: cpu
model:
  num_bins: 5
  skip_type: sum
  recurrent_block_type: convlstm
  num_encoders: 3
  base_num_channels: 16
  num_residual_blocks: 2
  use_upsample_conv: true
  norm: null
