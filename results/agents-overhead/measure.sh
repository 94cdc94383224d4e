#!/usr/bin/env bash
# The bridge's cost to a Python agent (docs/agents.md): a random agent's whole run on a fast
# task, in agent steps per second of the run's wall time, beside the env's own step rate
# from env-check, alternated REPS times. Run from the repository root on a quiet machine:
#
#     bash results/agents-overhead/measure.sh > results/agents-overhead/rates.csv
set -euo pipefail
bin=target/release/tdmpc-bench
task=${TASK:-gym:Pendulum-v1}
steps=${STEPS:-200000}
reps=${REPS:-5}
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
echo "rep,task,env_check_steps_per_s,random_agent_steps_per_s,ratio"
for rep in $(seq 1 "$reps"); do
    env_rate=$("$bin" env-check "$task" --seed "$rep" | awk '/^speed:/ {print $2}')
    rm -rf "$out/run"
    PYTHONPATH=examples/agents "$bin" train --algo py:random_agent:Random --task "$task" --seed "$rep" \
        --env-steps "$steps" --eval-every "$steps" --eval-episodes 1 --threads 1 --out "$out/run" >/dev/null 2>&1
    wall=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['wall_s'])" "$out/run/manifest.json")
    python3 -c "import sys; e,w,s=float(sys.argv[1]),float(sys.argv[2]),int(sys.argv[3]); a=s/w; print(f'{sys.argv[4]},{sys.argv[5]},{e:.0f},{a:.0f},{a/e:.3f}')" \
        "$env_rate" "$wall" "$steps" "$rep" "$task"
done
