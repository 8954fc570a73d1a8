#!/usr/bin/env bash
# Submit a sharded evaluation to SLURM: a job array of N shard tasks (tools/cluster/slurm_eval.sbatch:
# one GPU and one policy server each, shard i -> OUT/shard<i>) and a merge job that starts once all
# N succeeded (--dependency=afterok:<array job id>; a failed shard cancels it) and writes OUT.
# Run it from the repository root (the jobs run .venv/bin/python there):
#
#   bash tools/cluster/submit_eval.sh 16 checkpoint=runs/x/checkpoints/last.ckpt sim=libero suite=all out=eval/libero
#   DRY_RUN=1 bash tools/cluster/submit_eval.sh 16 ...    # print the sbatch commands, submit nothing
#
# The arguments after N are evaluate keys, passed to every shard; checkpoint= and out=DIR are
# required, shard= is the array's. Before anything is queued, the keys get the checks evaluate
# runs before it loads a model (a typo fails here, not in N jobs after the queue wait), and a
# DeepSpeed checkpoint folder is refused (every task would consolidate it at once: pass the
# .consolidated.ckpt of `python -m affordvla.consolidate`); CHECK=0 skips that.
# SBATCH_ARGS: extra sbatch options for both jobs (e.g. "--partition=gpu --account=x"); ARRAY_ARGS /
# MERGE_ARGS: for one of them only (e.g. ARRAY_ARGS="--time=4:00:00 --cpus-per-task=16");
# PARALLEL=K runs at most K shards at a time (--array=0-(N-1)%K).
set -euo pipefail
die() { echo "submit_eval.sh: $*" >&2; exit 2; }
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
PY="${PYTHON:-.venv/bin/python}"

usage="usage: bash tools/cluster/submit_eval.sh N checkpoint=PATH out=DIR [evaluate key=value ...]"
(( $# >= 1 )) || die "$usage"
N=$1; shift
[[ $N =~ ^[1-9][0-9]*$ ]] || die "the shard count must be an integer >= 1, got '$N'; $usage"
[[ -z ${PARALLEL:-} || ${PARALLEL} =~ ^[1-9][0-9]*$ ]] || die "PARALLEL=$PARALLEL: need an integer >= 1"
OUT="" CKPT=""
for a in "$@"; do
  case $a in
    out=*) OUT=${a#out=} ;;
    checkpoint=*) CKPT=${a#checkpoint=} ;;
    shard=*) die "shard= is set per array task (task i of $N runs shard=i/$N); drop $a" ;;
    merge=*) die "merge= is the merge job's (it merges OUT/shard0 ... OUT/shard$((N - 1))); drop $a" ;;
  esac
done
[[ -n $CKPT ]] || die "checkpoint=PATH is required; $usage"
[[ -n $OUT ]] || die "out=DIR is required (shard i writes DIR/shard<i>, the merge DIR); $usage"
[[ -x $PY ]] || die "no $PY here: run from the repository root (the jobs run it from the submit directory) or set PYTHON"

if [[ ${CHECK:-1} != 0 ]]; then
  [[ -e $CKPT ]] || die "checkpoint=$CKPT does not exist (relative paths are taken from this directory, where the jobs run)"
  "$PY" - "$N" "$@" <<'EOF'
import sys
from pathlib import Path

from affordvla.errors import ConfigError
from affordvla.evaluation.runner import check_eval_config, compose_eval_config

n, argv = int(sys.argv[1]), sys.argv[2:]
try:
    cfg = compose_eval_config([*argv, f"shard={n - 1}/{n}"])
    check_eval_config(cfg)
    ckpt = Path(cfg.checkpoint)
    if ckpt.is_dir():
        from affordvla.inference.checkpoint import is_checkpoint, is_deepspeed_checkpoint

        if is_deepspeed_checkpoint(ckpt):  # evaluate would consolidate it in every task at once, into one temp file
            raise ConfigError(f"checkpoint={ckpt} is a DeepSpeed folder, which each of the {n} tasks would consolidate "
                              f"at the same time: consolidate it once (python -m affordvla.consolidate checkpoint={ckpt}) "
                              "and pass the .consolidated.ckpt it writes")
        if not is_checkpoint(ckpt):
            raise ConfigError(f"checkpoint={ckpt} is a folder but not a checkpoint (a DeepSpeed or exported policy folder)")
except ConfigError as exc:
    print(f"submit_eval.sh: {exc} (nothing submitted)", file=sys.stderr)
    sys.exit(2)
EOF
fi

read -r -a common <<< "${SBATCH_ARGS:-}"
read -r -a array_extra <<< "${ARRAY_ARGS:-}"
read -r -a merge_extra <<< "${MERGE_ARGS:-}"
array_cmd=(sbatch --parsable "--array=0-$((N - 1))${PARALLEL:+%$PARALLEL}" ${common[@]+"${common[@]}"}
           ${array_extra[@]+"${array_extra[@]}"} "$HERE/slurm_eval.sbatch" "$@")
merge_tail=(--kill-on-invalid-dep=yes ${common[@]+"${common[@]}"} ${merge_extra[@]+"${merge_extra[@]}"}
            "$HERE/slurm_eval_merge.sbatch" "shards=$N" "out=$OUT")
# the tasks take their shard from SLURM, not from a SHARD_* the submitting shell happens to export
unset SHARD_INDEX SHARD_COUNT

if [[ -n ${DRY_RUN:-} && ${DRY_RUN} != 0 ]]; then
  echo "ARRAY_JOB_ID=\$($(printf '%q ' "${array_cmd[@]}" | sed 's/ $//'))"
  echo "sbatch --parsable --dependency=afterok:\$ARRAY_JOB_ID $(printf '%q ' "${merge_tail[@]}" | sed 's/ $//')"
  exit 0
fi

command -v sbatch > /dev/null || die "sbatch not found (not on a SLURM login node?); DRY_RUN=1 prints the commands"
reply=$("${array_cmd[@]}")
job=${reply%%;*}   # --parsable: "jobid" or "jobid;cluster"
[[ $job =~ ^[0-9]+$ ]] || die "could not read the array's job id from sbatch --parsable: '$reply'"
mreply=$(sbatch --parsable "--dependency=afterok:$job" "${merge_tail[@]}")
echo "submitted array job $job: $N shards -> $OUT/shard0 ... $OUT/shard$((N - 1))"
echo "submitted merge job ${mreply%%;*} (after every shard succeeded) -> $OUT/results.json"
