# LIBERO-Object at CPU scale (scale=cpu_libero_object: scale=cpu_libero on the LIBERO-Object recording,
# data/libero_object, and its official init states). make reproduce-libero-cpu runs the full method and the no-affordance
# row on it:
#   python -m affordvla.ablate table=integration_cpu preset=cpu_libero_object seeds=[0,1] \
#     rows=[ablation_no_affordance,ablation_afford_vla]
description: LIBERO-Object at CPU scale (scale=cpu_libero_object; 100 episodes on the official init states per seed)
scale: cpu_libero_object
sim: libero
trials: 10
workers: 2
eval_overrides: [suite=libero_object, spec.renderer=fast, spec.camera_size=128]
eval_in_fit: true
fit_timeout_s: 7200
eval_timeout_s: 2400
