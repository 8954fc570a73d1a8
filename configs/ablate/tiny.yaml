# Minutes-scale CPU runs of every ablation row on the built-in pick_cube sim (robosuite):
#   python -m affordvla.ablate table=pooling preset=tiny [seeds=[0,1,2]]
# Every row trains the tiny random-init model for a few steps on one small recorded dataset (the
# first row records it to data/pick_cube_ablate_tiny, relative to the working directory, the rest
# reuse it by fingerprint) and is evaluated on a few sim episodes at the end of training.
# A smoke test of the whole pipeline, not a replication: expect success rates near 0.
description: tiny CPU ablation on pick_cube (few steps, 24 recorded episodes, 10 eval episodes per seed)
fit:
  - backbone=tiny
  - affordance_head=tiny
  - action_head=dit_tiny
  - optim=cpu_fast
  - trainer=cpu
  - data=pick_cube
  - record.enabled=true
  - record.task=pick_cube
  - record.episodes=24
  - record.workers=2
  - record.seed=0
  - record.out=data/pick_cube_ablate_tiny
  - data.batch_size=16
  - pooling.k=4
  - trainer.max_steps=120
  - trainer.val_check_interval=120
  - trainer.num_sanity_val_steps=0
  - trainer.enable_progress_bar=false
  - logger=csv
# (no schedule overrides: each row keeps its paper schedule, scaled to max_steps)
schedule: {}
rows:
  # The external rows' frozen segmenter must also run at evaluation time, where the sim sends no
  # masks: the colour-prompted segmenter makes them from the images and instruction, in training
  # (the recorded GT masks stay the `masks` key) and in sim alike.
  ablation_integration_c_external: [affordance.segmenter=color_prompt, "data.mask_keys=[masks]"]
  ablation_main_b_external: [affordance.segmenter=color_prompt, "data.mask_keys=[masks]"]
sim: pick_cube
trials: 10
workers: 2
eval_in_fit: true     # the training callback evaluates the final checkpoint; ablate reuses its result
fit_timeout_s: 1800
eval_timeout_s: 900
