#!/usr/bin/env bash
# A/B of mimalloc's purge delay: `perf` on cartpole-swingup dimensions, auto precision, 1 and 2
# threads, alternating the old behaviour (MIMALLOC_PURGE_DELAY=1000, mimalloc 3's default) and
# the binary's default since it sets the delay to -1 (never purge); two rounds each.
# Run from the repository root on a quiet machine: bash results/perf/purge-delay/run.sh
set -euo pipefail
bin=${BIN:-target/release/tdmpc-bench}
out=results/perf/purge-delay
for round in 1 2; do
  MIMALLOC_PURGE_DELAY=1000 "$bin" perf --task dmc:cartpole-swingup --threads 1,2 --precision auto \
    --reps 15 --out "$out/purge-1000-round$round/perf.csv"
  "$bin" perf --task dmc:cartpole-swingup --threads 1,2 --precision auto \
    --reps 15 --out "$out/never-round$round/perf.csv"
done
for f in "$out"/*/perf.csv; do echo "== $f"; cut -d, -f1-6 "$f"; done
