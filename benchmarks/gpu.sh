#!/usr/bin/env bash
# The GPU benchmarks in one call (about 5 minutes on one H100): the solve against its peers, the
# sensitivities, Monte Carlo, float64 against float32. JSON under benchmarks/results/*_gpu.json.
# Needs an environment with rpsjax and a CUDA jax installed (pip install -e '.[test]' "jax[cuda12]").
# SMOKE=1 runs every step at a tiny size on whatever device there is (the check on a CPU).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ "${SMOKE:-0}" = 1 ]; then
  N=2000; SCIPY=5; CHECK=100; CHUNKS=2; REPEATS=1; TAG=smoke
else
  N=1000000; SCIPY=20; CHECK=2000; CHUNKS=8; REPEATS=3; TAG=gpu
fi
OUT=benchmarks/results
python -c "import jax; print('devices:', jax.devices())"
python benchmarks/bench_solve.py --n "$N" --repeats "$REPEATS" --scipy "$SCIPY" --check "$CHECK" --json "$OUT/solve_$TAG.json"
python benchmarks/bench_sensitivity.py --n "$N" --repeats "$REPEATS" --scipy 1 --json "$OUT/sensitivity_$TAG.json"
python benchmarks/bench_montecarlo.py --chunks "$CHUNKS" --repeats "$REPEATS" --rss "" --output "$OUT/montecarlo_$TAG.json"
python benchmarks/bench_precision.py --n "$N" --repeats "$REPEATS" --json "$OUT/precision_$TAG.json"
