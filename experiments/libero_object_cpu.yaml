# @package _global_
# The full Afford-VLA on LIBERO-Object at CPU scale (configs/scale/cpu_libero_object.yaml):
# experiment=libero_spatial_cpu on the LIBERO-Object recording (data/libero_object, 20 scripted
# episodes per task, recorded on first use) and its official init states.
#   python -m affordvla.fit experiment=libero_object_cpu
defaults:
  - override /scale: cpu_libero_object
  - override /affordance: internal
  - override /schedule: two_stage
  - override /pooling: topk_st

name: libero_object_cpu
report:
  enabled: true
