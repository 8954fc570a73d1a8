# wandb sweep: the "integration_cpu" table (the paper's integration rows that run on CPU, plus dense soft pooling;
# paper Tab. tab:ablation_affordance_integration and tab:ablation_mask_pooling). make reproduce-cpu runs it offline.
# One run per row x seed (method: grid). Rows (ablations/<row>.yaml, paper LIBERO avg success %):
#   ablation_no_affordance                 (a) Baseline  (paper 95.4)
#   ablation_implicit                      (b) Implicit Internal Affordance  (paper 95.9)
#   ablation_pooling_hard                  (d) Explicit Internal Affordance + Hard Pooling  (paper 91.3)
#   ablation_pooling_soft                  Explicit Internal + Dense Soft Pooling  (paper 96.0)
#   ablation_afford_vla                    (e) Explicit Internal Affordance (top-k ST)  (paper 97.4)
#
# With a wandb server (logged in: `wandb login` or WANDB_API_KEY):
#   wandb sweep ablations/integration_cpu.sweep.yaml        # prints the sweep id ENTITY/PROJECT/ID
#   wandb agent ENTITY/PROJECT/ID                  # on each machine; runs until the grid is done
# The agent starts: /usr/bin/env python -m affordvla.fit experiment=<row> seed=<k> scale=cpu logger=wandb
#   run_dir=runs/ablate/integration_cpu/<row>/seed<k>   (the layout `python -m affordvla.ablate table=integration` collects)
# The rows run at scale=cpu (the `scale=cpu` line of `command`: the built-in task at the demo's
# settings, configs/scale/cpu.yaml); without that line they run at their own scale, the paper's.
#
# Offline (no server; the same commands, one after the other, failed runs reported and skipped):
#   python -m affordvla.sweep ablations/integration_cpu.sweep.yaml dry_run=true     # print the commands
#   python -m affordvla.sweep ablations/integration_cpu.sweep.yaml [max_runs=N] [preset=tiny] [-- FIT_OVERRIDE ...]
# or Hydra's multirun: python -m affordvla.fit -m experiment=ablation_no_affordance,ablation_implicit seed=0,1
# The whole table, trained, evaluated and rendered beside the paper's numbers:
#   python -m affordvla.ablate table=integration_cpu preset=cpu seeds=[0,1]
name: afford-vla-ablation-integration-cpu
project: affordvla
method: grid
metric:
  name: val/action_mse
  goal: minimize
parameters:
  experiment:
    values:
      - ablation_no_affordance
      - ablation_implicit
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
  - scale=cpu
  - logger=wandb
  - run_dir=runs/ablate/integration_cpu/${name}/seed${seed}
