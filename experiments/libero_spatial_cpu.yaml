# @package _global_
# The full Afford-VLA (two-stage, top-k ST pooling, internal affordance) on LIBERO-Spatial at CPU
# scale (configs/scale/cpu_libero.yaml): record (or reuse) 20 scripted-expert episodes per task in
# LIBERO's own envs, train multi-task over the suite's 10 tasks, evaluate the final checkpoint on
# the official init states (10 per task) through the evaluation callback, and write a report.
#   python -m affordvla.fit experiment=libero_spatial_cpu
# The same checkpoint again, or on more init states:
#   python -m affordvla.evaluate checkpoint=runs/libero_spatial_cpu/<run>/checkpoints/last.ckpt \
#     sim=libero suite=libero_spatial trials=50 spec.renderer=fast spec.camera_size=128
defaults:
  - override /scale: cpu_libero
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: topk_st

name: libero_spatial_cpu
report:
  enabled: true
