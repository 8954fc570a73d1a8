# The composed training config: one group per swappable axis of the method (affordance, pooling,
# schedule, and the parts: backbone, affordance_head, action_head) and one for how big the run is
# (scale: paper, cpu, tiny, smoke; configs/scale/, it selects the parts, data, optimiser, trainer
# and evaluation). `experiment=NAME` picks a file from experiments/ or ablations/: an ablation row
# selects only the method's axes (and the paper's scale), `scale=cpu` runs it on the built-in task.
defaults:
  - fit_schema
  - _self_
  - backbone: tiny
  - affordance_head: tiny
  - pooling: topk_st
  - affordance: internal
  - schedule: two_stage
  - action_head: dit_tiny
  - data: synthetic
  - optim: cpu_fast
  - trainer: cpu
  - logger: csv
  - callbacks: default
  - resume: never
  - scale: smoke
  - experiment: null

name: affordvla
seed: 0
run_dir: runs/${name}/${now:%Y%m%d-%H%M%S}

hydra:
  run:
    dir: ${run_dir}
  sweep:
    dir: runs/multirun/${now:%Y%m%d-%H%M%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
