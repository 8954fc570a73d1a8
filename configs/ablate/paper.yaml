# The paper's settings (Sec. 4 / Tab. implementation_details): Qwen3-VL-4B-Instruct, the two-way
# affordance decoder, DiT-B action head, AdamW with the paper's LR groups, 144K steps with DeepSpeed
# ZeRO-2 in bf16 on every visible GPU (trainer=deepspeed_zero2), two-stage rows with a 4K-step
# affordance warmup, LIBERO in LeRobot format with affordance masks (python -m affordvla.annotate),
# logged to wandb.
#   AFFORDVLA_QWEN3VL_4B=/models/Qwen3-VL-4B-Instruct AFFORDVLA_LIBERO_DATA=/data/libero \
#     python -m affordvla.ablate table=pooling preset=paper seeds=[0,1,2]
# Notes:
# - A row is itself an experiment (experiment=<row>), so the settings of
#   experiments/libero_afford_vla.yaml are repeated here as overrides (keep the two in step;
#   tests/ablation/test_ablate.py checks the main ones agree).
# - No LIBERO sim evaluation is wired into configs/sim yet: sim is null, our rows show
#   "not evaluated" beside the paper's numbers until one is (then set sim: <name> and trials: 500,
#   the paper's 50 trials x 10 tasks per suite).
# - One GPU without DeepSpeed: overrides=[trainer=gpu]; batch 16 per GPU (data=libero).
description: paper scale (Qwen3-VL-4B, LIBERO, 144K steps, DeepSpeed ZeRO-2 on GPUs); needs the weights and the dataset
fit:
  - backbone=qwen3vl_4b
  - affordance_head=two_way
  - action_head=dit_b
  - optim=adamw
  - trainer=deepspeed_zero2
  - data=libero
  - logger=wandb
  - backbone.gradient_checkpointing=true
  - pooling.k=16
  - pooling.tau=1.0
  - affordance_head.num_queries=4
  - trainer.devices=4
  - trainer.max_steps=144000
  - data.batch_size=16
  - data.image_size=224
  - optim.warmup_steps=5000
  - optim.warmup_ratio=null
  - "data.sources=[{root: '${oc.env:AFFORDVLA_LIBERO_DATA,/data/libero}/libero_spatial'}, {root: '${oc.env:AFFORDVLA_LIBERO_DATA,/data/libero}/libero_object'}, {root: '${oc.env:AFFORDVLA_LIBERO_DATA,/data/libero}/libero_goal'}, {root: '${oc.env:AFFORDVLA_LIBERO_DATA,/data/libero}/libero_10'}]"
schedule:
  # paper: stage 1 = 4K steps of affordance warmup, stage 2 = 140K steps (the trainer's max_steps: 144K
  # in all); stage 1 warms the LR up over 400 steps (the paper's 5K would exceed it), stage 2 over 5K
  two_stage: [schedule.stages.0.steps=4000, schedule.stages.0.fraction=null, schedule.stages.0.warmup_steps=400]
rows: {}
sim: null
trials: 500
workers: 8
eval_in_fit: false
