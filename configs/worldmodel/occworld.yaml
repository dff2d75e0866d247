# OccWorld as published (arXiv 2311.16038, config/occworld.py): 72,385,578 parameters.
tokenizer:
  grid_shape: [200, 200, 16]
  num_classes: 18
  class_dim: 8
  base_channels: 64
  channel_mult: [1, 2, 4]
  num_res_blocks: 2
  attn_at_latent: true
  latent_dim: 128
  codebook_size: 512
  beta: 1.0
transformer:
  channels: [128, 256, 512]
  num_heads: 8
  temporal_layers: 6
  ego_layers: 2
  ffn_mult: 4
  max_frames: 15
  ego_dim: 128
num_history: 5
num_future: 6
