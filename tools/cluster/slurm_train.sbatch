#!/usr/bin/env bash
# Multi-node Afford-VLA training on SLURM with Lightning's own SLURM launcher: srun starts one task
# per GPU, Lightning's SLURMEnvironment reads ranks and the master address from SLURM, and DeepSpeed
# ZeRO-2 shards optimizer state and gradients across all of them.
#
#   sbatch --nodes=2 tools/cluster/slurm_train.sbatch experiment=libero_afford_vla
#   sbatch --nodes=2 tools/cluster/slurm_train.sbatch experiment=libero_afford_vla resume=auto   # after a preemption
#
# SIGTERM (scancel, preemption) also checkpoints at the current step, without a requeue
# (affordvla.training.preemption). The run folder is locked (.affordvla.lock); the requeued job
# (same SLURM job id) takes the lock over. Every extra argument is a fit override. The run dir is fixed per experiment and job name (not a
# timestamp, which every task would compute for itself), so `resume=auto` continues the same run.
#SBATCH --job-name=affordvla
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=4          # = GPUs per node = trainer.devices
#SBATCH --gpus-per-node=4
#SBATCH --cpus-per-task=12
#SBATCH --time=48:00:00
#SBATCH --signal=SIGUSR1@120         # 2 min before the limit: last.ckpt at the current step, scontrol requeue, exit 138
#SBATCH --requeue
#SBATCH --output=%x-%j.out
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 TOKENIZERS_PARALLELISM=false
export TORCH_EXTENSIONS_DIR="${TORCH_EXTENSIONS_DIR:-$PWD/.cache/torch_extensions}"
NAME="${AFFORDVLA_RUN_NAME:-$SLURM_JOB_NAME}"
srun .venv/bin/python -m affordvla.fit \
  trainer.num_nodes="$SLURM_JOB_NUM_NODES" trainer.devices="$SLURM_NTASKS_PER_NODE" \
  run_dir="runs/$NAME/slurm" resume=auto "$@"
