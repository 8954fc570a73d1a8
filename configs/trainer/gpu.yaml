accelerator: gpu
precision: bf16-mixed
max_steps: 144000
log_every_n_steps: 50
