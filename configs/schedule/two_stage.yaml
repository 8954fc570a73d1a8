# Stage 1 warms up the affordance path (GT pooling, mask loss only; the action head and W_aff
# frozen, and a pretrained VLM too); stage 2 pools predicted logits, everything trainable.
# Stage 1's length, frozen parts and LR warmup come from the scale (scale.stage1; paper: 4K of
# 144K steps with the VLM frozen); override them there or here (schedule.stages.0.fraction=...).
name: two_stage
stages:
  - name: affordance_warmup
    steps: ${scale.stage1.steps}
    fraction: ${scale.stage1.fraction}
    pool_with: gt
    freeze: ${scale.stage1.freeze}
    act_loss_weight: 0.0
    aff_loss_weight: 1.0
    warmup_steps: ${scale.stage1.warmup_steps}
  - name: joint
    pool_with: predicted
    act_loss_weight: 1.0
    aff_loss_weight: 0.5
