#!/usr/bin/env bash
# The reduced-scale paper campaign on one GPU machine, in time-limited calls (docs/results.md).
#
#   CALL_SECONDS=540 RESUME=runs/campaign.tgz PACK=$OUT/campaign.tgz bash benchmarks/campaign/run.sh
#   SEEDS="0" ROWS="GS-Dynamics*" ... bash benchmarks/campaign/run.sh   # only some runs this call
#
# Each call rebuilds whatever is missing of the $BENCHMARK benchmark (deterministic from its seed,
# resumable; by default paper-320-varied, since a model trained on paper-320's fixed scheme diverged on
# scenes of another Gaussian density: docs/results.md, "GPU-trained models"), then trains the study's
# runs on for what is left of CALL_SECONDS (each run checkpoints and stops at the budget, mid-epoch if
# need be), and evaluates the runs that finish. A call brings
# back $RUNS and $LOGS packed in one tarball, $PACK (the device tool returns no deeply nested folders),
# written on exit; the next call, on any machine, carries it in as $RESUME and goes on from it. A finished
# run's records outlive the tarball once kept in the repository (benchmarks/campaign/records.py keep).
# The run and log folders are named after $BENCHMARK; a tarball of the fixed-scheme campaign of
# 2026-12-21 goes on with BENCHMARK=paper-320 RUNS=runs/study-gpu LOGS=runs/campaign-logs.
# One run trains at a time: a paper-preset run held 20-57 GB of an 80 GB H100, and four side by side
# ran out of memory; the 16 cores read its windows (12 loader workers: a paper-320 window takes
# ~0.25 s of one core to read, 12 make a batch).
set -euo pipefail
CALL_SECONDS=${CALL_SECONDS:-540}
BENCHMARK=${BENCHMARK:-paper-320-varied}  # a name of warpgs.data.generate.BENCHMARKS
DATA=${DATA:-runs/data-$BENCHMARK}
RUNS=${RUNS:-runs/study-$BENCHMARK}
SCENARIOS=${SCENARIOS:-bowling cube_stacks}  # a subset builds and trains only those (the rest in a later call)
LOGS=${LOGS:-runs/campaign-logs-$BENCHMARK}
MARGIN_SECONDS=${MARGIN_SECONDS:-75}  # the last steps, checkpoints and an evaluation after the budget
PACK_SECONDS=${PACK_SECONDS:-20}  # kept for packing at the end of the call, whatever the runs do
ADOPT_SECONDS=${ADOPT_SECONDS:-300}  # left at least, or bundled models wait for the next call (> 154 s seen)
RESUME=${RESUME:-}  # a tarball a call before wrote ($PACK), or nothing for a fresh campaign
PACK=${PACK:-runs/campaign.tgz}
WORKERS=${WORKERS:-12}
SEEDS=${SEEDS:-0 1 2}
# Rows of both.json to train in this call, comma-separated (their names hold spaces; default: all),
# e.g. ROWS="GS-Dynamics*,warpgs + rigid prior".
ROWS=${ROWS:-}
export PYTHONUNBUFFERED=1  # a step stopped by its timeout still shows what it printed
start=$SECONDS
if (( PACK_SECONDS >= MARGIN_SECONDS )); then  # else the study's hard limit could reach 0 (no limit) or below
    echo "campaign: PACK_SECONDS ($PACK_SECONDS) must be below MARGIN_SECONDS ($MARGIN_SECONDS)" >&2
    exit 2
fi
if [ -n "$RESUME" ]; then
    tar -xzf "$RESUME"
    echo "campaign: resumed from $RESUME"
fi
mkdir -p "$LOGS" "$RUNS" "$(dirname "$PACK")"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader >> "$LOGS/gpu.txt"
( while sleep 20; do nvidia-smi --query-gpu=memory.used,utilization.gpu --format=csv,noheader >> "$LOGS/gpu.txt"; done ) &
monitor=$!
trap 'kill $monitor 2>/dev/null || true; tar -czf "$PACK" "$RUNS" "$LOGS" && echo "campaign: packed $PACK"' EXIT

python - "$LOGS/rows.json" "$ROWS" <<'PY'
import json, sys
rows = json.load(open("benchmarks/campaign/both.json"))
names = [name.strip() for name in sys.argv[2].split(",") if name.strip()] or list(rows)
unknown = [n for n in names if n not in rows]
if unknown:
    sys.exit(f"ROWS names {unknown}, not rows of benchmarks/campaign/both.json ({list(rows)})")
json.dump({n: rows[n] for n in names}, open(sys.argv[1], "w"))
PY
for scenario in $SCENARIOS; do
    if ! timeout $(( CALL_SECONDS - MARGIN_SECONDS - (SECONDS - start) )) python -m warpgs.data.generate \
            --benchmark "$BENCHMARK" --scenario "$scenario" --out "$DATA" --workers 16 --device cuda 2>&1 \
            | tr '\r' '\n' | tail -n 3; then
        echo "campaign: the data is not complete yet after $(( SECONDS - start )) s; call again to go on"
        exit 0
    fi
done
echo "campaign: data ready after $(( SECONDS - start )) s ($(du -sh "$DATA" | cut -f1))"
# Runs finished on earlier machines (their records in the repository) count as finished, and so do
# the bundled models of this campaign among the call's rows and seeds, evaluated here (a soft step: a
# failure there leaves them to be trained).
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"  # the records script imports warpgs from the tree
timeout 60 python benchmarks/campaign/records.py restore --benchmark "$BENCHMARK" --runs "$RUNS" | tee -a "$LOGS/study.log"
adopt=(--benchmark "$BENCHMARK" --runs "$RUNS" --data "$DATA" --rows "$LOGS/rows.json" --scenarios $SCENARIOS
       --seeds $SEEDS)
to_adopt=$(timeout 60 python benchmarks/campaign/records.py adopt "${adopt[@]}" --list || echo "unknown")
left=$(( CALL_SECONDS - MARGIN_SECONDS - (SECONDS - start) ))
if [ -n "$to_adopt" ] && (( left < ADOPT_SECONDS )); then
    # An evaluation cut off by its timeout is lost, and the study would train the runs again instead.
    echo "campaign: ${left} s left, under ADOPT_SECONDS ($ADOPT_SECONDS) for adopting $to_adopt; call again"
    exit 0
fi
timeout "$left" python benchmarks/campaign/records.py adopt "${adopt[@]}" --device cuda 2>&1 | tee -a "$LOGS/study.log" \
    || echo "campaign: adopting the bundled models failed (see above); they will be trained"
left=$(( CALL_SECONDS - MARGIN_SECONDS - (SECONDS - start) ))
if (( left < 60 )); then
    echo "campaign: ${left} s left, too little to train; call again"
    exit 0
fi
report=$(echo "report ${ROWS:-all rows} seeds $SEEDS" | tr -c 'A-Za-z0-9\n' '_')  # a call's selection: its own report
minutes=$(python -c "print(round($left / 60, 2))")
common=(--scale paper --data "$DATA" --runs "$RUNS" --stop-after-minutes "$minutes" --scenarios $SCENARIOS
        --set device=cuda --set epochs=5 --set samples_per_scene=4 --set loader_workers=$WORKERS
        --set hard_example_mining=false --parallel 1)
# The runs stop themselves at the budget; the hard limit keeps PACK_SECONDS for the pack however they
# end (a call the device tool cuts off returns no tarball: seen when a run's exit took a minute).
timeout -k 5 $(( CALL_SECONDS - PACK_SECONDS - (SECONDS - start) )) python -m warpgs.study --rows "$LOGS/rows.json" \
    --seeds $SEEDS --out "$LOGS/$report" "${common[@]}" >> "$LOGS/study.log" 2>&1 \
    || echo "campaign: the study exited with an error or was stopped at the call's limit (see $LOGS)"
tail -n 20 "$LOGS/study.log"
shopt -s nullglob  # no run folder yet: no summary line
for metrics in "$RUNS"/*/*/*/metrics.jsonl; do  # where the steps' time went: loader wait against the step
    python - "$metrics" <<'PY' || echo "campaign: $metrics could not be summarised"
import statistics as st, sys
from warpgs.formats.metrics_log import read_records
r = [x for x in read_records(sys.argv[1]) if 'step_s' in x]
gaps = [round(b['time'] - a['time']) for a, b in zip(r, r[1:]) if b['epoch'] != a['epoch']]
if r:
    print(sys.argv[1], len(r), 'steps: median wait', round(st.median(x['wait_s'] for x in r), 3),
          's, median copy + augmentation', round(st.median(x.get('prep_s', float('nan')) for x in r), 3),
          's, median step', round(st.median(x['step_s'] for x in r), 3), 's; from an epoch\'s last step to the',
          'next\'s first (a call between them counts too):', gaps, 's')
PY
done
echo "campaign: call done after $(( SECONDS - start )) s"
