#!/usr/bin/env bash
# A/B of the written-out backward pass (crates/tdmpc/src/update.rs, model/backward.rs) against
# the autograd update before it: `perf` on cartpole-swingup dimensions (auto and fp32, 1 and 2
# threads) and walker-walk (auto, 2 threads), the two binaries alternating, three rounds; then
# the median over the rounds of each binary's per-round medians.
# Run from the repository root on a quiet machine (nothing else of ours running):
#   BEFORE=<binary built at the commit before> AFTER=target/release/tdmpc-bench \
#     bash results/perf/backward/run.sh
set -euo pipefail
: "${BEFORE:?set BEFORE to the tdmpc-bench binary built before the change}"
after=${AFTER:-target/release/tdmpc-bench}
out=results/perf/backward
for round in 1 2 3; do
  for side in before after; do
    bin=$BEFORE; [ "$side" = after ] && bin=$after
    "$bin" perf --task dmc:cartpole-swingup --threads 1,2 --precision auto,fp32 --reps 9 \
      --out "$out/$side-round$round/cartpole.csv" > /dev/null
    "$bin" perf --task dmc:walker-walk --threads 2 --precision auto --reps 9 \
      --out "$out/$side-round$round/walker.csv" > /dev/null
  done
done
python3 - "$out" <<'PY'
import csv, glob, statistics, sys
from collections import defaultdict
runs = defaultdict(list)
for path in sorted(glob.glob(f"{sys.argv[1]}/*-round*/[cw]*.csv")):
    side = path.split("/")[-2].split("-")[0]
    for row in csv.DictReader(open(path)):
        key = (row["task"], row["precision"], row["threads"])
        runs[key + (side,)].append((float(row["plan_ms"]), float(row["update_ms"]), float(row["agent_step_ms"])))
print("task,precision,threads,side,rounds,plan_ms,update_ms,agent_step_ms (medians over rounds)")
for key in sorted(runs):
    cols = list(zip(*runs[key]))
    print(",".join(key) + f",{len(runs[key])}," + ",".join(f"{statistics.median(c):.1f}" for c in cols))
PY
