checkpoint_every_n_steps: null   # null: only at the end (last.ckpt)
save_last: true
save_top_k: -1
lr_monitor: true
# closed-loop sim evaluation of checkpoint files in background processes (affordvla.training.sim_eval)
sim_eval:
  enabled: false
  every_n_steps: 1000
  at_end: true             # also evaluate the final step
  sim: pick_cube
  trials: 20
  workers: 2
  seed: 1000000            # episode i uses seed+i; disjoint from the scenes affordvla.record draws by default
  timeout_s: 1800.0        # per evaluation; killed (whole process group) and reported past it
  max_concurrent: 1        # more due while full: queued (checkpoint kept), run when a slot frees
  command: null            # null: [python, -m, affordvla.evaluate]
  overrides: []            # extra key=value evaluator arguments; CLI: 'callbacks.sim_eval.overrides=["videos=0"]'
  env: {}                  # extra environment for the evaluator; CLI: +callbacks.sim_eval.env.CUDA_VISIBLE_DEVICES=1
  weights_only: true       # eval checkpoints without optimizer state
