# The CPU reproduction (make reproduce-cpu): the integration table's rows that run here, plus dense
# soft pooling, on the built-in pick_cube task at the demo's settings (experiment=quickstart):
#   python -m affordvla.ablate table=integration_cpu preset=cpu seeds=[0,1]
# Every row trains the tiny random-init model for the demo's steps on the demo's recorded dataset
# (data/pick_cube, relative to the working directory: recorded by the first row or by `make demo`,
# reused by fingerprint) and is evaluated on 50 sim episodes per seed at the end of training.
# The two-stage rows use the demo's schedule (stage 1 trains the from-scratch VLM with the head).
# Keep these overrides in step with experiments/quickstart.yaml (a test compares them).
description: CPU reproduction on pick_cube at the demo's settings (100 recorded episodes, 50 eval episodes per seed)
fit:
  - backbone=tiny
  - affordance_head=tiny
  - action_head=dit_tiny
  - optim=cpu_fast
  - trainer=cpu
  - data=pick_cube
  - record.enabled=true
  - record.task=pick_cube
  - record.episodes=100
  - record.workers=2
  - record.seed=0
  - record.out=data/pick_cube
  - data.batch_size=32
  - data.cache=memory
  - pooling.k=4
  - pooling.position_frequencies=4
  - pooling.position_weights=mask
  - optim.lr_vlm=6.0e-4
  - optim.lr_action_head=2.0e-3
  - optim.lr_rest=2.0e-3
  - trainer.max_steps=2000
  - trainer.val_check_interval=1000
  - trainer.num_sanity_val_steps=0
  - trainer.enable_progress_bar=false
  - logger=csv
schedule:
  two_stage:
    - "schedule.stages=[{name: affordance_warmup, fraction: 0.2, pool_with: gt, freeze: [action_head, w_aff], act_loss_weight: 0.0, aff_loss_weight: 1.0}, {name: joint, pool_with: predicted, act_loss_weight: 1.0, aff_loss_weight: 0.5}]"
rows: {}
sim: pick_cube
trials: 50
workers: 2
eval_in_fit: true     # the training callback evaluates the final checkpoint; ablate reuses its result
fit_timeout_s: 3600
eval_timeout_s: 1200
