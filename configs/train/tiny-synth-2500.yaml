# The recipe of the checkpoint shipped until 24 Dec 2026 (2500 tokenizer steps, stage 2 on
# the first 8 train scenes): reconstruction mIoU 48.7 %, below the 60 % target, which is why
# it was replaced by tiny-synth.yaml (8000 tokenizer steps, stage 2 on all 24 scenes).
# Kept because docs/model_history.md reports its runs. Same machine notes as tiny-synth.yaml.
seed: 1
tokenizer:
  ce_weight: 10.0
  lovasz_weight: 1.0
  vq_weight: 1.0
  lovasz_max_voxels: 32768    # random voxels per crop for the Lovasz term (CE uses all)
  crop_xy: 96
  codebook_data_init: true    # codes start as encoder latents (the uniform init collapsed)
  dead_code_every: 20         # codes unused for 20 steps restart at random latents
  class_weighting: enet       # unweighted CE reconstructed no object (recon mIoU 22 %)
  class_weight_frames: 200
  loop:
    max_steps: 2500
    batch_size: 1
    log_every: 10
    checkpoint_every: 25
    keep_checkpoints: 2
    val_every: 0              # validate once, at the end
    max_val_samples: 24       # val frames spread evenly over the split (CPU time)
    amp: auto
    optim: {lr: 0.001, weight_decay: 0.01, warmup_steps: 30, warmup_start_lr: 1.0e-5,
            min_lr: 1.0e-5, grad_clip_norm: 35.0}
worldmodel:
  protocol: clean
  code_weight: 1.0
  disp_weight: 0.1
  disp_all_modes: true
  max_train_scenes: 8         # first 8 scenes of the split (token cache: 240 frames, 160 windows)
  loop:
    max_steps: 240
    batch_size: 1
    log_every: 5
    checkpoint_every: 10
    keep_checkpoints: 2
    val_every: 0
    max_val_samples: 8        # val windows spread evenly over the split (CPU time)
    amp: auto
    optim: {lr: 0.002, weight_decay: 0.01, warmup_steps: 15, warmup_start_lr: 1.0e-5,
            min_lr: 1.0e-5, grad_clip_norm: 35.0}
