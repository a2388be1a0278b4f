#!/usr/bin/env bash
# The ablation of the unsupervised loss's robust terms on real pairs (issue 22): the same student, pairs,
# steps and seed, one term changed per run; scored by `bench_accuracy.py --real only` on the four
# labelled tiles (none of them is read in training). Resumable: run it again (a finished run is kept).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
PAIRS="us3d:../shared/data/us3d-unlabelled/jax?gt=0"
STEPS=${STEPS:-300}
run() {  # name, loss JSON
  OMP_NUM_THREADS=1 "$PY" benchmarks/run_real.py --name "$1" --manner unsupervised --pairs "$PAIRS" \
    --steps "$STEPS" --eval-every 100 --patience 10 --loss "$2" >> "benchmarks/real/$1.log" 2>&1
}
mkdir -p benchmarks/real
# which runs: all by default, or the names given (e.g. `benchmarks/run_ablation.sh abl-vmin`)
ONLY="$*"
for spec in "abl-base|{}" "abl-vmin|{\"vshifts\": [-2, -1, 0, 1, 2]}" "abl-grad|{\"gradient\": 1.0}" \
            "abl-noocc|{\"occlusion_tau\": [1000000]}"; do
  name=${spec%%|*}
  if [ -z "$ONLY" ] || [[ " $ONLY " == *" $name "* ]]; then run "$name" "${spec#*|}"; fi
done
