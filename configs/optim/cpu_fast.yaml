# Larger LRs for the tiny random-init models trained from scratch on CPU.
lr_vlm: 3.0e-4
lr_action_head: 1.0e-3
lr_rest: 1.0e-3
min_lr: 1.0e-5
