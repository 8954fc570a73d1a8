# wandb sweep: the "main_ablation" ablation table (paper Tab. tab:ablation_affordance_integration1: ablation on internal affordance generation and action alignment).
# One run per row x seed (method: grid). Rows (ablations/<row>.yaml, paper LIBERO avg success %):
#   ablation_no_affordance                 (a) Baseline (no affordance)  (paper 95.4)
#   ablation_external                      (b) External Affordance w Action Condition  (paper 96.5)
#   ablation_implicit                      (c) Internal Affordance w/o Action Condition  (paper 95.9)
#   ablation_afford_vla                    (d) Internal Affordance w Action Aligned (ours)  (paper 97.4)
#
# With a wandb server (logged in: `wandb login` or WANDB_API_KEY):
#   wandb sweep ablations/main_ablation.sweep.yaml        # prints the sweep id ENTITY/PROJECT/ID
#   wandb agent ENTITY/PROJECT/ID                  # on each machine; runs until the grid is done
# The agent starts: /usr/bin/env python -m affordvla.fit experiment=<row> seed=<k> logger=wandb
#   run_dir=runs/ablate/main_ablation/<row>/seed<k>   (the layout `python -m affordvla.ablate table=main_ablation` collects)
# As written, the rows run at their own scale, the paper's (configs/scale/paper.yaml: Qwen3-VL-4B,
# LIBERO, GPUs); for a CPU sweep on the built-in task add `- scale=cpu` to `command` (offline: -- scale=cpu).
#
# Offline (no server; the same commands, one after the other, failed runs reported and skipped):
#   python -m affordvla.sweep ablations/main_ablation.sweep.yaml dry_run=true     # print the commands
#   python -m affordvla.sweep ablations/main_ablation.sweep.yaml [max_runs=N] [preset=tiny] [-- FIT_OVERRIDE ...]
# or Hydra's multirun: python -m affordvla.fit -m experiment=ablation_no_affordance,ablation_external seed=0,1
# The whole table, trained, evaluated and rendered beside the paper's numbers:
#   python -m affordvla.ablate table=main_ablation preset=tiny seeds=[0,1,2]
name: afford-vla-ablation-main_ablation
project: affordvla
method: grid
metric:
  name: val/action_mse
  goal: minimize
parameters:
  experiment:
    values:
      - ablation_no_affordance
      - ablation_external
      - ablation_implicit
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
  - run_dir=runs/ablate/main_ablation/${name}/seed${seed}
