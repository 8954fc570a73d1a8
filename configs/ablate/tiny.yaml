# Minutes-scale CPU runs of every ablation row on the built-in pick_cube sim, at scale=tiny
# (configs/scale/tiny.yaml: 24 recorded episodes, 120 steps, 10 sim episodes per seed):
#   python -m affordvla.ablate table=pooling preset=tiny [seeds=[0,1,2]]
# A smoke test of the whole pipeline, not a replication: expect success rates near 0.
description: tiny CPU ablation on pick_cube (scale=tiny; 10 eval episodes per seed)
scale: tiny
rows:
  # The external row's frozen segmenter must also run at evaluation time, where the sim sends no
  # masks: the colour-prompted segmenter makes them from the images and instruction, in training
  # (the recorded GT masks stay the `masks` key) and in sim alike.
  ablation_external: [affordance.segmenter=color_prompt, "data.mask_keys=[masks]"]
sim: pick_cube
trials: 10
workers: 2
eval_in_fit: true     # the training callback evaluates the final checkpoint; ablate reuses its result
fit_timeout_s: 1800
eval_timeout_s: 900
