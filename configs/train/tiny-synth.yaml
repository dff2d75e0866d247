# Run as 2 processes x 1 thread (torchrun --nproc_per_node 2 ... --threads 1): on a
# loaded 2-core machine two single-thread processes are several times faster than one
# process with 2 OpenMP threads. Batch 1 per process.
# Recipe of the shipped checkpoint occplan/checkpoints/occworld-tiny-synth.safetensors:
# configs/worldmodel/tiny.yaml trained on a synthetic train split on a 2-core CPU.
# Paper optimizer (AdamW, weight decay 0.01, cosine with warm-up, grad clip 35) with a
# higher peak learning rate and short warm-up for the short schedule, and the tokenizer
# trained on random 96 x 96 X-Y crops (same weights as the full-grid model, ~4x cheaper).
# 8000 tokenizer steps reach the 60 % reconstruction target (2500 gave 48.7 %:
# tiny-synth-2500.yaml, the recipe shipped before). The exact commands and measured
# numbers: MODEL_CARD.md.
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
    max_steps: 8000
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
  max_train_scenes: 24        # every scene of the split (token cache: 720 frames, 480 windows)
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
