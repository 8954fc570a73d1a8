accelerator: cpu
devices: 1
precision: 32-true
max_steps: 200
log_every_n_steps: 5
gradient_clip_val: 1.0
