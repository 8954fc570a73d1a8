checkpoint_every_n_steps: null   # null: only at the end (last.ckpt)
save_last: true
save_top_k: -1
lr_monitor: true
