#!/usr/bin/env bash
# bf16 rounding by instruction (AVX512-BF16) in the element-wise kernels, A/B: the code before
# and after, alternating, on a quiet machine, from the repository root:
#   BEFORE_CLI=<tdmpc-bench before> AFTER_CLI=<tdmpc-bench after> \
#   BEFORE_BENCH=<agent bench before> AFTER_BENCH=<agent bench after> bash results/perf/bf16-rounding/run.sh
# (`cargo bench -p tdmpc --bench agent --no-run` prints the bench executable's path.)
# Writes {before,after}-round{1,2,3}/ (the perf CSVs) and criterion.txt (round,bench,threads,side,median)
# beside this script.
set -euo pipefail
: "${BEFORE_CLI:?}" "${AFTER_CLI:?}" "${BEFORE_BENCH:?}" "${AFTER_BENCH:?}"
here=results/perf/bf16-rounding
export MIMALLOC_PURGE_DELAY=-1 # as the CLI runs (src/main.rs: keep_freed_pages)
echo "round,bench,threads,side,median" > $here/criterion.txt
for round in 1 2 3; do
  for side in before after; do
    cli=$BEFORE_CLI bench=$BEFORE_BENCH
    [ "$side" = after ] && cli=$AFTER_CLI bench=$AFTER_BENCH
    "$cli" perf --task dmc:cartpole-swingup --task dmc:walker-walk --precision auto --threads 1,2 --reps 15 \
      --out $here/$side-round$round/perf.csv > /dev/null
    for spec in 1:elu_bf16/ours_537x512 1:elu_bf16/ours_5370x512 1:update_bf16_1280x512/ours_elu_with_derivative \
      1:update_bf16_1280x512/ours_layer_norm_tanh_forward_backward 1:agent_auto/plan_1_envs 2:agent_auto/plan_1_envs \
      1:agent_auto/update 2:agent_auto/update; do
      threads=${spec%%:*} name=${spec#*:}
      median=$(TDMPC_BENCH_THREADS=$threads "$bench" --bench "^$name\$" --warm-up-time 1 --measurement-time 3 2>/dev/null |
        tr '\n' ' ' | sed -n 's/.*time: *\[[^ ]* [^ ]* \([^ ]*\) \([^ ]*\).*/\1 \2/p')
      echo "$round,$name,$threads,$side,$median" >> $here/criterion.txt
    done
  done
done
