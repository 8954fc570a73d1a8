# wandb sweep: the "pooling" ablation table (paper Tab. tab:ablation_mask_pooling: ablation on mask pooling designs).
# One run per row x seed (method: grid). Rows (ablations/<row>.yaml, paper LIBERO avg success %):
#   ablation_pooling_hard                  Hard Region Pooling  (paper 91.3)
#   ablation_pooling_soft                  Dense Soft Mask Pooling  (paper 96.0)
#   ablation_afford_vla                    Sparse Top-K ST Patch Pooling  (paper 97.4)
#
# With a wandb server (logged in: `wandb login` or WANDB_API_KEY):
#   wandb sweep ablations/pooling.sweep.yaml        # prints the sweep id ENTITY/PROJECT/ID
#   wandb agent ENTITY/PROJECT/ID                  # on each machine; runs until the grid is done
# The agent starts: /usr/bin/env python -m affordvla.fit experiment=<row> seed=<k> logger=wandb
#   run_dir=runs/ablate/pooling/<row>/seed<k>   (the layout `python -m affordvla.ablate table=pooling` collects)
# As written, the rows run at their own scale, the paper's (configs/scale/paper.yaml: Qwen3-VL-4B,
# LIBERO, GPUs); for a CPU sweep on the built-in task add `- scale=cpu` to `command` (offline: -- scale=cpu).
#
# Offline (no server; the same commands, one after the other, failed runs reported and skipped):
#   python -m affordvla.sweep ablations/pooling.sweep.yaml dry_run=true     # print the commands
#   python -m affordvla.sweep ablations/pooling.sweep.yaml [max_runs=N] [preset=tiny] [-- FIT_OVERRIDE ...]
# or Hydra's multirun: python -m affordvla.fit -m experiment=ablation_pooling_hard,ablation_pooling_soft seed=0,1
# The whole table, trained, evaluated and rendered beside the paper's numbers:
#   python -m affordvla.ablate table=pooling preset=tiny seeds=[0,1,2]
name: afford-vla-ablation-pooling
project: affordvla
method: grid
metric:
  name: val/action_mse
  goal: minimize
parameters:
  experiment:
    values:
      - ablation_pooling_hard
      - ablation_pooling_soft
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
  - run_dir=runs/ablate/pooling/${name}/seed${seed}
