# @package _global_
# Full Afford-VLA (internal affordance, two-stage schedule, top-k ST pooling) with a tiny
# random-init Qwen3-VL on the generated table-top scenes. CPU, a few minutes.
defaults:
  - override /scale: smoke
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: topk_st

name: synthetic_afford_vla
trainer:
  max_steps: 300
  val_check_interval: 100
pooling:
  k: 8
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
