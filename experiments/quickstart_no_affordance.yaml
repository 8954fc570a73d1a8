# @package _global_
# The quickstart's "no affordance" row: the same task, data, seeds, steps, batch and evaluation as
# experiment=quickstart (scale=cpu), with affordance.source=none (no <AFF> tokens, no head, no mask
# loss) and, as there is no affordance pathway to warm up, one stage over all steps.
#   python -m affordvla.fit experiment=quickstart_no_affordance
defaults:
  - override /scale: cpu
  - override /affordance: none
  - override /schedule: one_stage_pred
  - override /pooling: topk_st

name: quickstart_no_affordance
schedule:
  stages:
    - name: main
      pool_with: predicted
      act_loss_weight: 1.0
      aff_loss_weight: 0.0
trainer:
  enable_progress_bar: true
report:
  enabled: true
  targets:
    success_rate: 0.6
    mask_iou: 0.6
