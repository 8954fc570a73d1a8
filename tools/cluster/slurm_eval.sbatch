#!/usr/bin/env bash
# Sharded evaluation as a SLURM job array: array task i of n runs `affordvla.evaluate shard=i/n`
# with its own policy server (evaluate starts one on 127.0.0.1, a free port) on its own GPU (SLURM
# sets CUDA_VISIBLE_DEVICES, so device=cuda is the task's GPU) and writes OUT/shard<i>;
# tools/cluster/slurm_eval_merge.sbatch then merges the shards into OUT. Submit both at once:
#
#   bash tools/cluster/submit_eval.sh 16 checkpoint=runs/x/checkpoints/last.ckpt sim=libero suite=all out=eval/libero
#
# or the array alone (it must be 0-(n-1): SLURM_ARRAY_TASK_COUNT is the shard count n):
#
#   sbatch --array=0-15 tools/cluster/slurm_eval.sbatch checkpoint=... sim=libero suite=all out=eval/libero
#
# Every argument is an evaluate key (checkpoint=, sim=, trials=, workers=, max_steps=, ...), passed
# through; out=DIR is required (the evaluation's folder: shards in DIR/shard<i>, the merge in DIR),
# shard= is set here. Outside SLURM (one shard by hand, or a test), the environment says which:
#
#   SHARD_INDEX=0 SHARD_COUNT=2 DEVICE=cpu bash tools/cluster/slurm_eval.sbatch checkpoint=... out=eval/x
#
# SHARD_INDEX / SHARD_COUNT override SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT; DEVICE (default
# cuda) is the policy server's device unless device= is an argument; PYTHON (default .venv/bin/python).
# A requeued (preempted) task resumes its shard: episodes already in OUT/shard<i>/episodes are kept.
# Rerun only some shards of n (say 3 and 7 failed): SHARD_COUNT fixes n, the array gives the index,
#   sbatch --array=3,7 --export=ALL,SHARD_COUNT=16 tools/cluster/slurm_eval.sbatch ... out=eval/libero
# then slurm_eval_merge.sbatch shards=16 out=eval/libero. Give it a consolidated .ckpt (or an exported
# folder), not a DeepSpeed folder: every task would consolidate that at once (submit_eval.sh refuses it).
#SBATCH --job-name=affordvla-eval
#SBATCH --ntasks=1
#SBATCH --gres=gpu:1                 # one GPU per array task: its policy server
#SBATCH --cpus-per-task=8            # >= workers + 1: the sim workers are CPU processes
#SBATCH --time=12:00:00
#SBATCH --requeue
#SBATCH --output=%x-%A_%a.out
set -euo pipefail
die() { echo "slurm_eval.sbatch: $*" >&2; exit 2; }
cd "${SLURM_SUBMIT_DIR:-.}"

if [[ -n ${SHARD_INDEX:-} || -n ${SHARD_COUNT:-} ]]; then from=environment; else from=slurm; fi
INDEX="${SHARD_INDEX:-${SLURM_ARRAY_TASK_ID:-}}"
COUNT="${SHARD_COUNT:-${SLURM_ARRAY_TASK_COUNT:-}}"
[[ -n $INDEX ]] || die "no shard index: submit as a job array (sbatch --array=0-<n-1>, which sets SLURM_ARRAY_TASK_ID) or set SHARD_INDEX"
[[ -n $COUNT ]] || die "no shard count: submit as a job array (sbatch --array=0-<n-1>, which sets SLURM_ARRAY_TASK_COUNT) or set SHARD_COUNT"
[[ $INDEX =~ ^[0-9]+$ && $COUNT =~ ^[0-9]+$ ]] || die "shard index and count must be integers, got ${INDEX}/${COUNT}"
(( COUNT >= 1 && INDEX < COUNT )) || die "need 0 <= shard index < shard count, got ${INDEX}/${COUNT}"
if [[ $from == slurm && -n ${SLURM_ARRAY_TASK_MIN:-} ]] \
   && (( SLURM_ARRAY_TASK_MIN != 0 || ${SLURM_ARRAY_TASK_MAX:-0} != COUNT - 1 )); then
  die "the array must be --array=0-$((COUNT - 1)) (task i runs shard i/n, n = the task count $COUNT); got tasks ${SLURM_ARRAY_TASK_MIN}-${SLURM_ARRAY_TASK_MAX:-?}"
fi

OUT="" DEV="${DEVICE:-cuda}" CKPT="" args=()
for a in "$@"; do
  case $a in
    out=*) OUT=${a#out=} ;;
    device=*) DEV=${a#device=} ;;
    shard=*) die "shard= is set by the array (task i of n runs shard=i/n); drop $a" ;;
    merge=*) die "merge= is slurm_eval_merge.sbatch's job; this script runs one shard" ;;
    checkpoint=*) CKPT=${a#checkpoint=}; args+=("$a") ;;
    *) args+=("$a") ;;
  esac
done
[[ -n $CKPT ]] || die "checkpoint=PATH is required (the checkpoint every shard evaluates)"
[[ -n $OUT ]] || die "out=DIR is required: the evaluation's folder (shard i writes DIR/shard<i>, the merge DIR)"
if [[ -n ${SLURM_JOB_ID:-} && $DEV == cuda* && -z ${CUDA_VISIBLE_DEVICES:-} ]]; then
  echo "slurm_eval.sbatch: warning: device=$DEV but SLURM set no CUDA_VISIBLE_DEVICES (no GPU allocated? --gres=gpu:1)" >&2
fi

export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 TOKENIZERS_PARALLELISM=false
echo "[slurm_eval] shard ${INDEX}/${COUNT} on ${SLURMD_NODENAME:-$(hostname)}, device=$DEV (CUDA_VISIBLE_DEVICES=${CUDA_VISIBLE_DEVICES:-unset}) -> $OUT/shard$INDEX"
exec "${PYTHON:-.venv/bin/python}" -m affordvla.evaluate ${args[@]+"${args[@]}"} \
  shard="$INDEX/$COUNT" device="$DEV" out="$OUT/shard$INDEX"
