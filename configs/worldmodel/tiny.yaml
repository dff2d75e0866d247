# Tiny OccWorld for CPU training on synthetic 200x200x16 data: the same architecture
# (VQ-VAE with a 50x50 latent, 3-scale spatial-temporal U-net transformer with ego token)
# at reduced widths / depths. Parameter count and step times: docs/worldmodel.md.
tokenizer:
  grid_shape: [200, 200, 16]
  num_classes: 18
  class_dim: 8           # = paper; with 4 the tied class embedding trapped 4 classes (MODEL_CARD.md)
  base_channels: 16      # paper 64
  channel_mult: [1, 2, 4]
  num_res_blocks: 2
  attn_at_latent: false  # paper true; the mid-block attention stays
  latent_dim: 32         # paper 128
  codebook_size: 256     # paper 512
  beta: 1.0
transformer:
  channels: [32, 64, 128]  # paper [128, 256, 512]
  num_heads: 4             # paper 8
  temporal_layers: 2       # paper 6
  ego_layers: 1            # paper 2
  ffn_mult: 4
  max_frames: 15
  ego_dim: 32              # = channels[0]
  ego_residual: true       # modes = prior + correction (paper: false)
  ego_acceleration: true   # prior = constant-acceleration extrapolation (else constant velocity)
  code_copy_logit: 5.0      # copy prior: learned logit on each input code, starts here (paper: 0, off)
  code_copy_warp: true      # ... taken from where each place was, moved by the ego motion (occplan)
  code_still_logit: 5.0     # ... and a second one on the same cell's code: what moves with the ego (occplan)
num_history: 5
num_future: 6
