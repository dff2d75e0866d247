# The OccWorld paper's training recipe (arXiv 2311.16038; public config/train_vqvae.py and
# config/occworld.py): AdamW lr 1e-3, weight decay 0.01, cosine schedule with linear
# warm-up from 1e-6, grad-norm clip 35, batch 1 per GPU on 8 GPUs, 200 epochs.
# Steps below are 200 epochs of the nuScenes train split (about 28k keyframes in 700
# scenes) at 8 processes x batch 1: 200 * 28130 / 8 ~ 703k tokenizer steps and
# 200 * (28130 - 700 * 10) / 8 ~ 528k transformer steps (windows of 11 frames).
# Launch: torchrun --nproc_per_node 8 -m worldmodel.train.cli tokenizer --config
#   configs/worldmodel/occworld.yaml --train-config configs/train/occworld.yaml ...
seed: 0
tokenizer:
  ce_weight: 10.0
  lovasz_weight: 1.0
  vq_weight: 1.0
  lovasz_max_voxels: 0        # exact Lovasz over all 640k voxels (cheap on a GPU)
  loop:
    max_steps: 703000
    batch_size: 1
    num_workers: 4
    log_every: 50
    checkpoint_every: 5000
    val_every: 35000          # ~10 epochs
    amp: auto                 # bf16 / fp16 autocast on GPUs, fp32 on CPUs
    optim: {lr: 0.001, weight_decay: 0.01, warmup_steps: 200, warmup_start_lr: 1.0e-6,
            min_lr: 1.0e-6, grad_clip_norm: 35.0}
worldmodel:
  protocol: clean             # 'occworld' reproduces the reference's future-leaking ego input
  code_weight: 1.0
  disp_weight: 0.1
  disp_all_modes: true
  loop:
    max_steps: 528000
    batch_size: 1
    num_workers: 4
    log_every: 50
    checkpoint_every: 5000
    val_every: 26000
    amp: auto
    optim: {lr: 0.001, weight_decay: 0.01, warmup_steps: 200, warmup_start_lr: 1.0e-6,
            min_lr: 1.0e-6, grad_clip_norm: 35.0}
