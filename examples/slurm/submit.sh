#!/usr/bin/env bash
# Submit a sweep as N shards (a Slurm job array) and a merge that runs once they all succeed:
#
#   GRAPH=graphs/basis-study.ron OUT=/shared/out/table1 CACHE=/shared/bssrdf-cache \
#   SWEEP_ARGS="--vary basis.count=10,20,30 --swap-each basis=piecewise_constant_basis,legendre_basis" \
#   BSSRDF=$PWD/target/release/bssrdf examples/slurm/submit.sh 4
#
# Prints the array's and the merge's job ids.
set -euo pipefail
shards="${1:?usage: submit.sh SHARDS}"
here="$(cd "$(dirname "$0")" && pwd)"
export BSSRDF GRAPH OUT CACHE SWEEP_ARGS
array=$(sbatch --parsable --export=ALL --array="1-$shards" "$here/sweep.sbatch")
merge=$(sbatch --parsable --export=ALL --dependency="afterok:$array" "$here/merge.sbatch")
echo "$array $merge"
