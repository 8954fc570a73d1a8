lr_vlm: 1.0e-5
lr_action_head: 1.0e-4
lr_rest: 2.5e-5
min_lr: 1.0e-6
betas: [0.9, 0.95]
weight_decay: 1.0e-8
warmup_steps: null
warmup_ratio: 0.05
