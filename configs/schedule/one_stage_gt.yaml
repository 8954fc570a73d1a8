# Pool with ground-truth masks throughout (no action->mask gradient; train/infer mismatch).
name: one_stage_gt
stages:
  - name: main
    pool_with: gt
    act_loss_weight: 1.0
    aff_loss_weight: 0.5
