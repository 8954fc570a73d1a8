# @package _global_
# scale=cpu_libero_object: scale=cpu_libero on LIBERO-Object -- its recording (data/libero_object,
# 20 scripted-expert episodes per task, recorded on first use) and its official init states.
#   python -m affordvla.fit experiment=libero_object_cpu
#   python -m affordvla.fit experiment=ablation_no_affordance scale=cpu_libero_object
defaults:
  - cpu_libero
  - override /data: libero_object_scripted

scale:
  name: cpu_libero_object
  description: LIBERO-Object at CPU scale (scale=cpu_libero on the LIBERO-Object recording and init states)
record:
  suite: libero_object
callbacks:
  sim_eval:
    overrides: [suite=libero_object, spec.renderer=fast, spec.camera_size=128, videos=2]
