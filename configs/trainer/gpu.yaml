accelerator: gpu
devices: 1
precision: bf16-mixed
max_steps: 144000
log_every_n_steps: 50
gradient_clip_val: 1.0
