# The composed training config: one group per swappable axis. `experiment=NAME` picks a file
# from experiments/ or ablations/ (each swaps groups and sets a few leaves).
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
