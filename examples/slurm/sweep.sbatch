#!/usr/bin/env bash
# One shard of a sweep per array task: `sbatch --array=1-N sweep.sbatch` (submit.sh does it).
# Every task writes into the same output folder and shares one cache folder, both on a file
# system all nodes see; the last task to finish writes sweep.csv, sweep.md and sweep.html.
#SBATCH --job-name=bssrdf-sweep
#SBATCH --cpus-per-task=2
#SBATCH --output=bssrdf-sweep-%A_%a.log
set -euo pipefail

: "${BSSRDF:=bssrdf}"                       # the binary, e.g. $REPO/target/release/bssrdf
: "${GRAPH:?set GRAPH to the graph file}"
: "${OUT:?set OUT to the shared output folder}"
: "${CACHE:?set CACHE to the shared cache folder}"
: "${SWEEP_ARGS:?set SWEEP_ARGS to the --vary / --swap-each arguments}"

shards="${SLURM_ARRAY_TASK_COUNT:?run as a job array: sbatch --array=1-N}"
# shellcheck disable=SC2086  # SWEEP_ARGS holds several arguments
exec "$BSSRDF" sweep "$GRAPH" $SWEEP_ARGS --shard "$SLURM_ARRAY_TASK_ID/$shards" --out "$OUT" --cache-dir "$CACHE"
