#!/usr/bin/env bash
# The long fuzz run of crates/suite/tests/fuzz.rs: batches of PROPTEST_CASES cases per
# property, each batch with its own RNG seed, until SECONDS_TOTAL have passed or a property
# fails (proptest then saves the failing case in crates/suite/tests/fuzz.proptest-regressions).
# Run from the repository root with the Makefile's build environment, e.g.
#   make test  (once, to build), then  bash results/fuzz/run.sh 1800 > results/fuzz/long-run.log
set -euo pipefail
total=${1:-1800}
cases=${PROPTEST_CASES:-50000}
end=$((SECONDS + total))
batch=0
while [ "$SECONDS" -lt "$end" ]; do
  batch=$((batch + 1))
  echo "batch $batch: seed $batch, $cases cases per property, ${SECONDS}s of ${total}s"
  PROPTEST_CASES=$cases PROPTEST_RNG_SEED=$batch \
    cargo test --release -p suite --test fuzz -- --test-threads 1 2>&1 | grep -E "^test |test result|panicked|minimal failing"
done
echo "done: $batch batches in ${SECONDS}s"
