# resume=auto: continue <run_dir>/checkpoints/last.ckpt, else the newest last.ckpt of an earlier
# run of the same name, else start fresh (tools/cluster/slurm_train.sbatch uses it after a requeue)
mode: auto
