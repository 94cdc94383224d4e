#!/usr/bin/env bash
# Sharing the machine: a short TD-MPC run started while two other busy processes (`yes`) hold
# the cores, once with --threads 2 (the default before the thread count followed the idle
# cores) and once with the default (the idle cores: 1 here); then the same two without them.
# Run from the repository root, with nothing else running: bash results/perf/sharing/run.sh
set -euo pipefail
bin=${BIN:-target/release/tdmpc-bench}
out=results/perf/sharing
work=$(mktemp -d)
run() { # NAME THREAD-ARGS...
  local name=$1; shift
  /usr/bin/time -f "$name wall_s=%e" "$bin" train --task dmc:cartpole-swingup --seed 1 --env-steps 1600 \
    --eval-every 1600 --eval-episodes 1 --set seed_steps=100 "$@" --out "$work/$name" 2>&1 \
    | grep -E "wall_s=|note:" | tee -a "$out/times.txt"
}
: > "$out/times.txt"
yes > /dev/null & a=$!; yes > /dev/null & b=$!
sleep 1
run busy-threads-2 --threads 2
run busy-default
kill $a $b
run quiet-threads-2 --threads 2
run quiet-default
rm -rf "$work"
