#!/usr/bin/env bash
# The update alone, A/B: the criterion bench `agent` (crates/tdmpc/benches/agent.rs) built
# before the change and after it, alternating, five rounds of each of update at auto and fp32,
# 1 and 2 threads; prints criterion's median per call. Run from the repository root on a quiet
# machine, with the two bench executables (`cargo bench -p tdmpc --bench agent --no-run`
# prints each one's path):
#   BEFORE=<agent bench built before> AFTER=<agent bench built after> bash results/perf/backward/criterion.sh
set -euo pipefail
: "${BEFORE:?}" "${AFTER:?}"
export MIMALLOC_PURGE_DELAY=-1 # as the CLI runs (src/main.rs: keep_freed_pages)
for round in 1 2 3 4 5; do
  for bench in agent_auto/update agent_fp32/update; do
    for threads in 1 2; do
      for side in before after; do
        bin=$BEFORE; [ "$side" = after ] && bin=$AFTER
        median=$(TDMPC_BENCH_THREADS=$threads "$bin" --bench "^$bench\$" --warm-up-time 1 --measurement-time 3 \
          2>/dev/null | sed -n 's/.*time: *\[[^ ]* [^ ]* \([^ ]*\) \([^ ]*\).*/\1 \2/p' | head -1)
        echo "$round,$bench,$threads,$side,$median"
      done
    done
  done
done
