# The paper's settings, at scale=paper (configs/scale/paper.yaml: Qwen3-VL-4B-Instruct, the two-way
# affordance decoder, DiT-B, 144K steps with DeepSpeed ZeRO-2 in bf16, two-stage rows with a 4K-step
# affordance warmup, LIBERO in LeRobot format with affordance masks, logged to wandb):
#   AFFORDVLA_QWEN3VL_4B=/models/Qwen3-VL-4B-Instruct AFFORDVLA_LIBERO_DATA=/data/libero \
#     python -m affordvla.ablate table=pooling preset=paper seeds=[0,1,2]
# Notes:
# - No LIBERO sim evaluation is wired into this preset yet: sim is null, our rows show
#   "not evaluated" beside the paper's numbers (evaluate the checkpoints with
#   `python -m affordvla.evaluate sim=libero ...`, 50 trials x 10 tasks per suite).
# - One GPU without DeepSpeed: overrides=[trainer=gpu,trainer.devices=1]; batch 16 per GPU.
description: paper scale (Qwen3-VL-4B, LIBERO, 144K steps, DeepSpeed ZeRO-2 on GPUs); needs the weights and the dataset
scale: paper
sim: null
trials: 500
workers: 8
eval_in_fit: false
