# The CPU reproduction (make reproduce-cpu): the integration table's rows that run here, plus dense
# soft pooling, at scale=cpu (configs/scale/cpu.yaml: the built-in pick_cube task at the demo's
# settings, the scale experiment=quickstart runs at):
#   python -m affordvla.ablate table=integration_cpu preset=cpu seeds=[0,1]
# Every row trains the tiny random-init model for the demo's 2,500 steps on the demo's recorded
# dataset (data/pick_cube: recorded by the first row or by `make demo`, reused by fingerprint) and
# is evaluated on 50 sim episodes per seed at the end of training.
description: CPU reproduction on pick_cube at the demo's settings (scale=cpu; 50 eval episodes per seed)
scale: cpu
sim: pick_cube
trials: 50
workers: 2
eval_in_fit: true     # the training callback evaluates the final checkpoint; ablate reuses its result
fit_timeout_s: 3600
eval_timeout_s: 1200
