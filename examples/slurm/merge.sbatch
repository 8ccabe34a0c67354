#!/usr/bin/env bash
# Merge the shards of a suncal sweep once every array task has succeeded (submit.sh adds
# --dependency=afterok:<array job>): $OUT/merged holds results.csv (identical to an unsharded
# run's), sensitivity.csv, plots/ and the manifest.
#SBATCH --job-name=suncal-merge
#SBATCH --cpus-per-task=1
#SBATCH --output=suncal-merge-%j.log
set -euo pipefail
: "${OUT:?set OUT to the sweep directory}"
SUNCAL=${SUNCAL:-suncal}
exec "$SUNCAL" sweep merge --out "$OUT/merged" "$OUT"/shard-*
