# DeepSpeed ZeRO-2 through Lightning (affordvla.training.strategies): optimizer state and gradients
# sharded across GPUs, bf16 mixed precision. Gradient accumulation and clipping are set here (the
# Trainer), never in a DeepSpeed JSON. Multi-node: README "Clusters" (torchrun / SLURM).
accelerator: gpu
devices: -1
num_nodes: 1
strategy: deepspeed
precision: bf16-mixed
max_steps: 144000
log_every_n_steps: 50
gradient_clip_val: 1.0
accumulate_grad_batches: 1
deepspeed:
  stage: 2
  offload_optimizer: false
  overlap_comm: true
  contiguous_gradients: true
  allgather_bucket_size: 200000000
  reduce_bucket_size: 200000000
  consolidate_at_end: true
