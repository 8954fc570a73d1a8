# LIBERO-Spatial at CPU scale (make reproduce-libero-cpu): the integration table's rows that run
# here, plus dense soft pooling, at scale=cpu_libero (configs/scale/cpu_libero.yaml: the tiny model
# at 128 px trained multi-task on 20 scripted-expert episodes per task of LIBERO-Spatial, recorded
# in LIBERO's own envs by the first row, reused by fingerprint):
#   python -m affordvla.ablate table=integration_cpu preset=cpu_libero seeds=[0,1]
# Each seed is evaluated by LIBERO's own predicates on the official init states 0..9 of each of the
# suite's 10 tasks (100 episodes), with the paper's protocol, at the end of training.
description: LIBERO-Spatial at CPU scale (scale=cpu_libero; 100 episodes on the official init states per seed)
scale: cpu_libero
sim: libero
trials: 10            # per task: init states 0..9 of each of the 10 tasks
workers: 2
eval_overrides: [suite=libero_spatial, spec.renderer=fast, spec.camera_size=128]
eval_in_fit: true     # the training callback evaluates the final checkpoint; ablate reuses its result
fit_timeout_s: 7200
eval_timeout_s: 2400
