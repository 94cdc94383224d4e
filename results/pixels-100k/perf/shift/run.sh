#!/usr/bin/env bash
# The pixel update before and after the random shift became one pass from the stored bytes
# (crates/tdmpc/src/augment.rs), alternating, two rounds, on a quiet machine, from the
# repository root:
#   BEFORE=<tdmpc-bench before> AFTER=<tdmpc-bench after> bash results/pixels-100k/perf/shift/run.sh
# Writes {before,after}-round{1,2}/perf.csv (and perf's other CSVs) beside this script.
set -euo pipefail
: "${BEFORE:?}" "${AFTER:?}"
here=results/pixels-100k/perf/shift
for round in 1 2; do
  for side in before after; do
    bin=$BEFORE; [ "$side" = after ] && bin=$AFTER
    "$bin" perf --task dmc:cartpole-swingup@pixels --threads 1,2 --precision auto --reps 5 \
      --out $here/$side-round$round/perf.csv > /dev/null
  done
done
