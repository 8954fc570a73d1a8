# DeepSpeed ZeRO-2 through Lightning (affordvla.training.strategies): optimizer state and gradients
# sharded across GPUs, bf16 mixed precision. Gradient accumulation and clipping are set here (the
# Trainer), never in a DeepSpeed JSON. Multi-node: README "Clusters" (torchrun / SLURM).
accelerator: gpu
devices: -1
strategy: deepspeed
precision: bf16-mixed
max_steps: 144000
log_every_n_steps: 50
