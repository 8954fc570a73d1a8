#!/usr/bin/env bash
# Multi-node training with torchrun (Lightning's TorchElasticEnvironment picks up the ranks):
# run on every node with the same MASTER_ADDR/PORT; NNODES, NODE_RANK and GPUS from your scheduler.
#
#   NNODES=2 NODE_RANK=0 GPUS=4 MASTER_ADDR=node0 bash tools/cluster/torchrun_train.sh experiment=libero_afford_vla
#   NNODES=2 NODE_RANK=1 GPUS=4 MASTER_ADDR=node0 bash tools/cluster/torchrun_train.sh experiment=libero_afford_vla
# One node, CPU processes (what CI runs):
#   NNODES=1 GPUS=2 bash tools/cluster/torchrun_train.sh trainer=deepspeed_zero2_cpu trainer.devices=2
set -euo pipefail
: "${NNODES:=1}" "${NODE_RANK:=0}" "${GPUS:=1}" "${MASTER_ADDR:=127.0.0.1}" "${MASTER_PORT:=29500}"
: "${RUN_DIR:=runs/torchrun/${RUN_NAME:-affordvla}}"   # fixed, shared by every rank (no per-rank timestamps)
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 TOKENIZERS_PARALLELISM=false
export TORCH_EXTENSIONS_DIR="${TORCH_EXTENSIONS_DIR:-$PWD/.cache/torch_extensions}"
exec "${PYTHON:-.venv/bin/python}" -m torch.distributed.run --nnodes="$NNODES" --node_rank="$NODE_RANK" --nproc_per_node="$GPUS" \
  --master_addr="$MASTER_ADDR" --master_port="$MASTER_PORT" \
  -m affordvla.fit trainer.num_nodes="$NNODES" trainer.devices="$GPUS" run_dir="$RUN_DIR" "$@"
