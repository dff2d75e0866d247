# Recipe of the shipped checkpoint's transformer retrained on the broadened synthetic world
# (every scenario kind: `occplan data synth --mix all`), with command-following ego modes.
# Stage 1 is tiny-synth.yaml's, unchanged: the shipped tokenizer is kept (its
# reconstruction on the mixed val splits, and why it is kept: MODEL_CARD.md), so only
# stage 2 runs (`--tokenizer` = the shipped checkpoint). Run as 2 processes x 1 thread
# (torchrun --nproc_per_node 2 ... --threads 1), batch 1 per process.
# Stage 2 differs from tiny-synth.yaml in the ego loss: each mode is trained only on the
# windows of its command (disp_all_modes: false, the reference OccWorld's rule: its pose
# loss weights every mode's L2 by the command one-hot), so the three modes follow the
# command; the displacement term is a pseudo-Huber of the L2 (smooth at zero error) and
# weighs 1.0 instead of 0.1, so the ego head's residual on the constant-acceleration prior
# learns corrections that depend on the scene (the plain norm kept it at the prior).
# The windows are drawn command-balanced (command_shares: right 25 %, left 25 %, straight
# 50 % of each epoch by the current frame's command; the split holds 5 % / 8 % / 87 %), so
# the right and left modes see turning windows often enough in 300 steps.
# Exact commands and measured numbers: MODEL_CARD.md.
seed: 1
tokenizer:
  ce_weight: 10.0
  lovasz_weight: 1.0
  vq_weight: 1.0
  lovasz_max_voxels: 32768
  crop_xy: 96
  codebook_data_init: true
  dead_code_every: 20
  class_weighting: enet
  class_weight_frames: 200
  loop:
    max_steps: 8000
    batch_size: 1
    log_every: 10
    checkpoint_every: 25
    keep_checkpoints: 2
    val_every: 0
    max_val_samples: 24
    amp: auto
    optim: {lr: 0.001, weight_decay: 0.01, warmup_steps: 30, warmup_start_lr: 1.0e-5,
            min_lr: 1.0e-5, grad_clip_norm: 35.0}
worldmodel:
  protocol: clean
  code_weight: 1.0
  disp_weight: 1.0            # tiny-synth.yaml: 0.1 on all three modes
  disp_all_modes: false       # each mode learns from its command's windows only
  disp_smooth: 0.5            # [m] pseudo-Huber: the plain norm's unit gradient at ~0 error kept the head at its prior
  max_train_scenes: 0         # every scene of the split
  command_shares: [0.25, 0.25, 0.5]  # right, left, straight share of each epoch's windows
  loop:
    max_steps: 300
    batch_size: 1
    log_every: 5
    checkpoint_every: 20
    keep_checkpoints: 2
    val_every: 0
    max_val_samples: 11       # val windows spread evenly over the split (CPU time)
    amp: auto
    optim: {lr: 0.002, weight_decay: 0.01, warmup_steps: 15, warmup_start_lr: 1.0e-5,
            min_lr: 1.0e-5, grad_clip_norm: 35.0}
