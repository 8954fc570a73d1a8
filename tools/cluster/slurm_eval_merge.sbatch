#!/usr/bin/env bash
# Merge the shards of a tools/cluster/slurm_eval.sbatch array into one evaluation: runs
# `affordvla.evaluate merge=[OUT/shard0,...,OUT/shard<n-1>] out=OUT` (no GPU: only results.json is
# read). tools/cluster/submit_eval.sh submits it with --dependency=afterok:<array job id>, so it
# starts once every shard succeeded; by hand:
#
#   sbatch --dependency=afterok:12345 tools/cluster/slurm_eval_merge.sbatch shards=16 out=eval/libero
#   bash tools/cluster/slurm_eval_merge.sbatch shards=2 out=eval/x          # anywhere, outside SLURM too
#
# shards=N (or SHARD_COUNT) and out=DIR are required; the shard folders are listed explicitly, so a
# missing one is named rather than left out, and a stale DIR/shard<k> (k >= N) of an earlier run is
# not read. Other arguments are merge keys (overwrite=true). The merge exits 2 when the shards
# disagree on checkpoint, sim, protocol, spec or plan, or an episode is missing or duplicated.
#SBATCH --job-name=affordvla-eval-merge
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=1
#SBATCH --time=00:30:00
#SBATCH --output=%x-%j.out
set -euo pipefail
die() { echo "slurm_eval_merge.sbatch: $*" >&2; exit 2; }
cd "${SLURM_SUBMIT_DIR:-.}"

COUNT="${SHARD_COUNT:-}" OUT="" args=()
for a in "$@"; do
  case $a in
    shards=*) COUNT=${a#shards=} ;;
    out=*) OUT=${a#out=} ;;
    merge=*) die "merge= is built here from out= and shards= (OUT/shard0 ... OUT/shard<n-1>); drop $a" ;;
    *) args+=("$a") ;;
  esac
done
[[ -n $COUNT ]] || die "shards=N (or SHARD_COUNT) is required: the array's shard count"
[[ $COUNT =~ ^[1-9][0-9]*$ ]] || die "shards=$COUNT: need an integer >= 1"
[[ -n $OUT ]] || die "out=DIR is required: the folder holding DIR/shard0 ... DIR/shard<n-1> (the merge is written there)"

dirs=()
for (( i = 0; i < COUNT; i++ )); do dirs+=("$OUT/shard$i"); done
list=$(IFS=,; echo "${dirs[*]}")
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 TOKENIZERS_PARALLELISM=false
echo "[slurm_eval_merge] merging $COUNT shards of $OUT"
exec "${PYTHON:-.venv/bin/python}" -m affordvla.evaluate "merge=[$list]" out="$OUT" ${args[@]+"${args[@]}"}
