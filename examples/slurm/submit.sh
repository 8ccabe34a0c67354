#!/usr/bin/env bash
# Submit a suncal sweep to Slurm: an N-task job array (one shard per task) and a merge job that
# starts only when every task succeeded. Prints the two job ids.
#   examples/slurm/submit.sh SPEC OUT N [extra sbatch options...]
# SUNCAL (the binary, default `suncal` on PATH) and BACKEND (auto|gpu|cpu) pass through.
set -euo pipefail
if [ $# -lt 3 ]; then
  echo "usage: $0 SPEC OUT N [sbatch options...]" >&2
  exit 2
fi
SPEC=$(realpath "$1"); OUT=$(realpath -m "$2"); N=$3; shift 3
here=$(dirname "$(realpath "$0")")
export SPEC OUT SUNCAL=${SUNCAL:-suncal} BACKEND=${BACKEND:-}
mkdir -p "$OUT"
array=$(sbatch --parsable --array="1-$N" --chdir="$OUT" --export=ALL "$@" "$here/sweep.sbatch")
array=${array%%;*}
merge=$(sbatch --parsable --dependency="afterok:$array" --kill-on-invalid-dep=yes --chdir="$OUT" --export=ALL "$@" "$here/merge.sbatch")
echo "$array ${merge%%;*}"
