# @package _global_
# The main job on the embedded default, on CPU: record (or reuse) the built-in robosuite task's
# expert demos with ground-truth masks, train the full Afford-VLA (two-stage schedule, top-k ST
# pooling, internal affordance) with a tiny random-init Qwen3-VL, evaluate the final checkpoint
# in sim through the evaluation callback, and write a report (<run_dir>/report/index.html).
# It is the ablation row experiment=ablation_afford_vla at scale=cpu (configs/scale/cpu.yaml),
# plus the report and a progress bar.
#   make demo   ==   python -m affordvla.fit experiment=quickstart
# CPU ablations (same data, seeds and evaluation):
#   python -m affordvla.fit experiment=quickstart pooling=hard
#   python -m affordvla.fit experiment=ablation_pooling_soft scale=cpu
#   python -m affordvla.fit experiment=quickstart_no_affordance   (affordance=none needs one stage)
defaults:
  - override /scale: cpu
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: topk_st

name: quickstart
trainer:
  enable_progress_bar: true
report:
  enabled: true
  targets:
    success_rate: 0.6
    mask_iou: 0.6
