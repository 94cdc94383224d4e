#!/usr/bin/env bash
# The pixel agent step before and after a change, alternating, two rounds, on a quiet machine,
# from the repository root:
#   BEFORE=<tdmpc-bench before> AFTER=<tdmpc-bench after> bash results/pixels-100k/perf/ab.sh DIR
# Writes DIR/{before,after}-round{1,2}/perf.csv (and perf's other CSVs).
set -euo pipefail
: "${BEFORE:?}" "${AFTER:?}"
here=${1:?the directory for the CSVs}
for round in 1 2; do
  for side in before after; do
    bin=$BEFORE; [ "$side" = after ] && bin=$AFTER
    "$bin" perf --task dmc:cartpole-swingup@pixels --threads 1,2 --precision auto --reps 5 \
      --out "$here/$side-round$round/perf.csv" > /dev/null
  done
done
