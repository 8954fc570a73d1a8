# @package _global_
# The no-affordance baseline on the same generated scenes and budget as synthetic_afford_vla.
defaults:
  - override /scale: smoke
  - override /affordance: none
  - override /schedule: one_stage_pred

name: synthetic_baseline
trainer:
  max_steps: 300
  val_check_interval: 100
# the generated scenes at data=synthetic's own size (scale=smoke shrinks them to 64 px, 16 samples)
data:
  image_size: 128
  num_train_samples: 512
  num_val_samples: 64
  batch_size: 8
  val_batch_size: 16
backbone:
  image:
    resize_to: [128, 128]
