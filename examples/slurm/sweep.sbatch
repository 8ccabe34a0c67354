#!/usr/bin/env bash
# One shard of a suncal sweep per array task. Submit with submit.sh, or by hand:
#   sbatch --array=1-8 --export=ALL,SPEC=spec.toml,OUT=runs/mysweep examples/slurm/sweep.sbatch
# Task K of the array runs shard K/N (N = the array's task count) into $OUT/shard-K. --resume
# makes a requeued or re-submitted task finish its shard instead of starting over; finished
# points are never run twice.
#SBATCH --job-name=suncal-sweep
#SBATCH --cpus-per-task=2
#SBATCH --output=suncal-sweep-%A_%a.log
set -euo pipefail
: "${SPEC:?set SPEC to the sweep spec}" "${OUT:?set OUT to the sweep directory}"
SUNCAL=${SUNCAL:-suncal}
K=$((SLURM_ARRAY_TASK_ID - SLURM_ARRAY_TASK_MIN + 1))
N=$SLURM_ARRAY_TASK_COUNT
mkdir -p "$OUT"
exec "$SUNCAL" sweep --spec "$SPEC" --out "$OUT/shard-$K" --shard "$K/$N" --resume ${BACKEND:+--backend "$BACKEND"}
