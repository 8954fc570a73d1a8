# The same ZeRO-2 path on CPU processes (gloo), for CI and laptops: 2 processes shard the optimizer
# state and gradients exactly as on GPUs. fp32 (DeepSpeed's CPU path; bf16 is slower on CPU anyway).
defaults:
  - deepspeed_zero2
accelerator: cpu
devices: 2
precision: 32-true
max_steps: 200
log_every_n_steps: 5
