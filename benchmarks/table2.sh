#!/usr/bin/env bash
# The paper's Table II from nothing: collect -> describe -> train the base driver -> mine its errors -> describe
# tasks 1-3 -> train the driver (its uncertainty head on the error labels) and the LM on them -> evaluate the driver
# alone, the driver corrected by the LM, and the LM alone, on the same benchmark and seeds -> the table.
#
#   benchmarks/table2.sh                  # CPU size (200 routes, the quick presets, smoke x 3 seeds)
#   benchmarks/table2.sh --paper --lm /models/vicuna-7b   # the paper's sizes, on a GPU machine
#
# Every stage is skipped when its output is complete, so the same command resumes; OUT (default runs/table2) holds
# everything. Settings come from the environment (defaults below; STOP_AFTER=STAGE stops there), and each stage's
# command is printed as it runs.
set -euo pipefail

PAPER=0
LM_PATH=""
while [ $# -gt 0 ]; do
  case "$1" in
    --paper) PAPER=1 ;;
    --lm) LM_PATH="$2"; shift ;;
    -h|--help) sed -n '2,10p' "$0"; exit 0 ;;
    *) echo "table2.sh: unknown argument $1 (expected --paper, --lm PATH)" >&2; exit 2 ;;
  esac
  shift
done

OUT=${OUT:-runs/table2}
WORKERS=${WORKERS:-2}
SEEDS=${SEEDS:-3}
if [ "$PAPER" = 1 ]; then
  ROUTES=${ROUTES:-1000}; PRESET=${PRESET:-paper}; BENCH=${BENCH:-long}; DEVICE=${DEVICE:-cuda}
  DRIVER_STEPS=${DRIVER_STEPS:-}; LM_STEPS=${LM_STEPS:-}; AGENT_HZ=${AGENT_HZ:-10}; LM_HZ=${LM_HZ:-10}
  LM_FLAGS=${LM_FLAGS:-"--train.precision bf16 --lora.rank 16"}
else
  ROUTES=${ROUTES:-200}; PRESET=${PRESET:-quick}; BENCH=${BENCH:-smoke}; DEVICE=${DEVICE:-cpu}
  DRIVER_STEPS=${DRIVER_STEPS:-}; LM_STEPS=${LM_STEPS:-}; AGENT_HZ=${AGENT_HZ:-5}; LM_HZ=${LM_HZ:-2}
  LM_FLAGS=${LM_FLAGS:-}
fi
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}

step() {  # step NAME DONE_FILE COMMAND...: run COMMAND unless DONE_FILE exists, then create it
  local name=$1 done_file=$2; shift 2
  if [ -e "$done_file" ]; then echo "== $name: done ($done_file)"; return; fi
  echo "== $name: $*"
  local started=$SECONDS
  "$@"
  touch "$done_file"
  echo "== $name: $((SECONDS - started)) s"
  if [ "${STOP_AFTER:-}" = "$name" ]; then echo "== stopping after $name (STOP_AFTER)"; exit 0; fi
}
steps() { [ -n "$1" ] && echo "--steps $1" || true; }

mkdir -p "$OUT"
# Markers, not outputs, say a stage ended: a stopped pd-collect writes its summary.json too.
step collect "$OUT/collected" \
  pd-collect --routes "$ROUTES" --out "$OUT/run" --workers "$WORKERS" --seed 0 --quiet
step describe "$OUT/c1/info.json" \
  pd-describe "$OUT/run" --out "$OUT/c1" --workers "$WORKERS" --quiet
# shellcheck disable=SC2046
step "train base driver" "$OUT/ck/driver0/trained" \
  pd-train driver --data "$OUT/c1" --out "$OUT/ck/driver0" --preset "$PRESET" $(steps "$DRIVER_STEPS") \
  --device "$DEVICE" --quiet
step "mine train" "$OUT/mined/train/mined.json" \
  pd-mine --data "$OUT/c1" --ckpt "$OUT/ck/driver0" --out "$OUT/mined/train" --device "$DEVICE" --quiet
step "mine validation" "$OUT/mined/validation/mined.json" \
  pd-mine --data "$OUT/c1" --ckpt "$OUT/ck/driver0" --out "$OUT/mined/validation" --split validation \
  --device "$DEVICE" --quiet
step "describe tasks 1-3" "$OUT/c3/info.json" \
  pd-describe "$OUT/run" --out "$OUT/c3" --tasks 1,2,3 --errors "$OUT/mined/train" \
  --errors "$OUT/mined/validation" --workers "$WORKERS" --quiet
# The driver again, now with the error labels for its uncertainty head (it reads task-1 rows only).
# shellcheck disable=SC2046
step "train driver" "$OUT/ck/driver/trained" \
  pd-train driver --data "$OUT/c3" --out "$OUT/ck/driver" --preset "$PRESET" $(steps "$DRIVER_STEPS") \
  --device "$DEVICE" --quiet
# shellcheck disable=SC2046,SC2086
step "train lm" "$OUT/ck/lm/trained" \
  pd-train lm --data "$OUT/c3" --out "$OUT/ck/lm" --preset "$PRESET" $(steps "$LM_STEPS") \
  ${LM_PATH:+--lm "$LM_PATH"} $LM_FLAGS --device "$DEVICE" --quiet
step "offline" "$OUT/offline-driver.json" \
  pd-eval offline --data "$OUT/c3" --ckpt "$OUT/ck/driver" --split validation --json "$OUT/offline-driver.json"
step "eval driver" "$OUT/evals/driver/done" sh -c "pd-eval run --agent driver --ckpt '$OUT/ck/driver' \
  --bench $BENCH --seeds $SEEDS --workers $WORKERS --agent-hz $AGENT_HZ --device $DEVICE --out '$OUT/evals/driver' \
  --quiet"
step "eval driver+lm" "$OUT/evals/driver+lm/done" sh -c "pd-eval run --agent driver+lm --ckpt '$OUT/ck/driver' \
  --lm-ckpt '$OUT/ck/lm' --bench $BENCH --seeds $SEEDS --workers $WORKERS --agent-hz $AGENT_HZ --device $DEVICE \
  --out '$OUT/evals/driver+lm' --quiet"
step "eval lm" "$OUT/evals/lm/done" sh -c "pd-eval run --agent lm --ckpt '$OUT/ck/lm' --bench $BENCH \
  --seeds $SEEDS --workers $WORKERS --agent-hz $LM_HZ --device $DEVICE --out '$OUT/evals/lm' --quiet"
pd-eval table "$OUT/evals/driver" "$OUT/evals/driver+lm" "$OUT/evals/lm" --csv "$OUT/table2.csv" --plots "$OUT/plots" \
  | tee "$OUT/table2.md"
python - "$OUT" <<'PY'
import json, sys
out = sys.argv[1]
info = json.load(open(f"{out}/c3/info.json"))
e = info["error_data"]
print(f"error data: {e['error_frames']} of {e['frames']} mined frames are errors "
      f"({e['error_frames'] / max(e['frames'], 1):.1%}); rows per task {info['task_counts']}; "
      f"{e['error_rows']} error rows, {e['keep_rows']} keep rows")
PY
