# wandb sweep: the "training_strategy" ablation table (paper Tab. tab:ablation_training_strategy: ablation on training strategies for affordance conditioning).
# One run per row x seed (method: grid). Rows (ablations/<row>.yaml, paper LIBERO avg success %):
#   ablation_training_one_stage_gt         One-Stage w/ GT Pooling  (paper 94.4)
#   ablation_training_one_stage_pred       One-Stage w/ Predicted Pooling  (paper 96.4)
#   ablation_afford_vla                    Two-Stage Warmup + Predicted Pooling (Ours)  (paper 97.4)
#
# With a wandb server (logged in: `wandb login` or WANDB_API_KEY):
#   wandb sweep ablations/training_strategy.sweep.yaml        # prints the sweep id ENTITY/PROJECT/ID
#   wandb agent ENTITY/PROJECT/ID                  # on each machine; runs until the grid is done
# The agent starts: /usr/bin/env python -m affordvla.fit experiment=<row> seed=<k> logger=wandb
#   run_dir=runs/ablate/training_strategy/<row>/seed<k>   (the layout `python -m affordvla.ablate table=training_strategy` collects)
# As written, the rows run at their own scale, the paper's (configs/scale/paper.yaml: Qwen3-VL-4B,
# LIBERO, GPUs); for a CPU sweep on the built-in task add `- scale=cpu` to `command` (offline: -- scale=cpu).
#
# Offline (no server; the same commands, one after the other, failed runs reported and skipped):
#   python -m affordvla.sweep ablations/training_strategy.sweep.yaml dry_run=true     # print the commands
#   python -m affordvla.sweep ablations/training_strategy.sweep.yaml [max_runs=N] [preset=tiny] [-- FIT_OVERRIDE ...]
# or Hydra's multirun: python -m affordvla.fit -m experiment=ablation_training_one_stage_gt,ablation_training_one_stage_pred seed=0,1
# The whole table, trained, evaluated and rendered beside the paper's numbers:
#   python -m affordvla.ablate table=training_strategy preset=tiny seeds=[0,1,2]
name: afford-vla-ablation-training_strategy
project: affordvla
method: grid
metric:
  name: val/action_mse
  goal: minimize
parameters:
  experiment:
    values:
      - ablation_training_one_stage_gt
      - ablation_training_one_stage_pred
      - ablation_afford_vla
  seed:
    values: [0, 1, 2]
program: affordvla.fit
command:
  - ${env}
  - ${interpreter}
  - -m
  - ${program}
  - ${args_no_hyphens}
  - logger=wandb
  - run_dir=runs/ablate/training_strategy/${name}/seed${seed}
