# Stage 1 warms up the affordance path (VLM, action head and W_aff frozen, GT pooling, mask loss
# only); stage 2 pools predicted logits, everything trainable. Paper: 4K + 140K steps.
name: two_stage
stages:
  - name: affordance_warmup
    fraction: 0.25
    pool_with: gt
    freeze: [vlm, action_head, w_aff]
    act_loss_weight: 0.0
    aff_loss_weight: 1.0
  - name: joint
    pool_with: predicted
    act_loss_weight: 1.0
    aff_loss_weight: 0.5
