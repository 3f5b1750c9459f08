#!/usr/bin/env bash
# The reduced-scale paper campaign on one GPU machine, in time-limited calls (docs/results.md).
#
#   CALL_SECONDS=540 bash benchmarks/campaign/run.sh      # again and again, with runs/study-gpu carried
#
# Each call rebuilds whatever is missing of the paper-320 benchmark (deterministic from its seed,
# resumable), then trains the study's runs on for what is left of CALL_SECONDS (each run checkpoints
# and stops at the budget, mid-epoch if need be), and evaluates the runs that finish. Outputs a call
# should bring back: $RUNS (checkpoints, metrics, evaluations) and $LOGS.
set -euo pipefail
CALL_SECONDS=${CALL_SECONDS:-540}
DATA=${DATA:-runs/data-paper-320}
RUNS=${RUNS:-runs/study-gpu}
SCENARIOS=${SCENARIOS:-bowling cube_stacks}  # a subset builds and trains only those (the rest in a later call)
LOGS=${LOGS:-runs/campaign-logs}
MARGIN_SECONDS=${MARGIN_SECONDS:-75}  # the last steps, checkpoints and an evaluation after the budget
start=$SECONDS
mkdir -p "$LOGS"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader >> "$LOGS/gpu.txt"
( while sleep 20; do nvidia-smi --query-gpu=memory.used,utilization.gpu --format=csv,noheader >> "$LOGS/gpu.txt"; done ) &
monitor=$!
trap 'kill $monitor 2>/dev/null || true' EXIT

for scenario in $SCENARIOS; do
    if ! timeout $(( CALL_SECONDS - MARGIN_SECONDS - (SECONDS - start) )) python -m warpgs.data.generate \
            --benchmark paper-320 --scenario "$scenario" --out "$DATA" --workers 16 --device cuda 2>&1 \
            | tr '\r' '\n' | tail -n 3; then
        echo "campaign: the data is not complete yet after $(( SECONDS - start )) s; call again to go on"
        exit 0
    fi
done
echo "campaign: data ready after $(( SECONDS - start )) s ($(du -sh "$DATA" | cut -f1))"
left=$(( CALL_SECONDS - MARGIN_SECONDS - (SECONDS - start) ))
if (( left < 60 )); then
    echo "campaign: ${left} s left, too little to train; call again"
    exit 0
fi
minutes=$(python -c "print(round($left / 60, 2))")
common=(--scale paper --data "$DATA" --runs "$RUNS" --stop-after-minutes "$minutes" --scenarios $SCENARIOS
        --set device=cuda --set epochs=5 --set samples_per_scene=4 --set loader_workers=2
        --set hard_example_mining=false)
python -m warpgs.study --rows benchmarks/campaign/warpgs.json --seeds 0 1 2 --parallel 6 \
    --out "$LOGS/report-warpgs" "${common[@]}" > "$LOGS/study-warpgs.log" 2>&1 &
warpgs=$!
python -m warpgs.study --rows benchmarks/campaign/gs_dynamics.json --seeds 0 --parallel 2 \
    --out "$LOGS/report-gs-dynamics" "${common[@]}" > "$LOGS/study-gs-dynamics.log" 2>&1 &
gs_dynamics=$!
wait $warpgs $gs_dynamics || echo "campaign: a study exited with an error (see $LOGS)"
tail -n 20 "$LOGS"/study-*.log
for log in "$RUNS"/*/*/*/train.log; do
    echo "== $log"; tr '\r' '\n' < "$log" | grep -v '^$' | tail -n 2
done
echo "campaign: call done after $(( SECONDS - start )) s"
