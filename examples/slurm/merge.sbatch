#!/usr/bin/env bash
# After every shard (submit.sh makes this job depend on the array): writes the sweep's tables
# from the shards' rows, whichever shard finished last, so the result is there even if the
# last shard could not write them.
#SBATCH --job-name=bssrdf-merge
#SBATCH --output=bssrdf-merge-%j.log
set -euo pipefail
: "${BSSRDF:=bssrdf}"
: "${OUT:?set OUT to the shared output folder}"
exec "$BSSRDF" sweep --merge "$OUT"
