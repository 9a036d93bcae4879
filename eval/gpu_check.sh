#!/usr/bin/env bash
# The GPU check: the --device tests and the four benchmarks on one device, in under 5 minutes,
# into ONE report file.
#
#   eval/gpu_check.sh                          # CUDA: what to run when a GPU is lent
#   eval/gpu_check.sh --device cpu             # dry mode: the same steps at tiny sizes on the CPU,
#                                              # proving the script and every command run
#   eval/gpu_check.sh --report /path/report.txt
#
# Python: $PYTHON (default: python). Run from anywhere; it runs in the repository root with
# PYTHONPATH set to it. Each step has a time limit (the limits sum to < 300 s for CUDA); a step
# that fails or runs out of time is recorded in the report and the next step runs. Exit status:
# 0 if every step passed, 1 if one failed, 2 if the device is unusable.
set -u

DEVICE=cuda
REPORT=""
while [ $# -gt 0 ]; do
  case "$1" in
    --device) DEVICE="$2"; shift 2 ;;
    --report) REPORT="$2"; shift 2 ;;
    -h|--help) sed -n '2,14p' "$0"; exit 0 ;;
    *) echo "gpu_check.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
done
case "$DEVICE" in cuda|cpu) ;; *) echo "gpu_check.sh: --device must be cuda or cpu, got '$DEVICE'" >&2; exit 2 ;; esac

ROOT="$(cd "$(dirname "$0")/.." && pwd)"
cd "$ROOT" || exit 2
PY="${PYTHON:-python}"
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
REPORT="${REPORT:-${OUT:-$ROOT}/gpu_check_report_${DEVICE}.txt}"
mkdir -p "$(dirname "$REPORT")"
: > "$REPORT"
START=$(date +%s)
FAILED=0
SUMMARY=""

log() { echo "$*" >> "$REPORT"; }

# step NAME LIMIT_S CMD...: run CMD with a time limit, its output into the report.
step() {
  local name="$1" limit="$2"; shift 2
  log ""
  log "=== $name (limit ${limit} s)"
  log "\$ $*"
  local t0 rc
  t0=$(date +%s)
  timeout "$limit" "$@" >> "$REPORT" 2>&1
  rc=$?
  local dt=$(( $(date +%s) - t0 ))
  [ "$rc" -eq 124 ] && log "--- TIMED OUT after ${limit} s"
  log "--- $name: exit status $rc, ${dt} s"
  [ "$rc" -ne 0 ] && FAILED=1
  SUMMARY="${SUMMARY}$(printf '%-16s exit %3d  %4d s' "$name" "$rc" "$dt")"$'\n'
}

log "gpu_check.sh --device $DEVICE, $(date -u +%Y-%m-%dT%H:%M:%SZ), $(git -C "$ROOT" rev-parse --short HEAD 2>/dev/null)"
log "host: $(uname -srm), $(nproc) cores, load average $(cut -d' ' -f1-3 /proc/loadavg)"
"$PY" -c "import torch; print('torch', torch.__version__, '| cuda available:', torch.cuda.is_available(),
'|', torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'no GPU')" >> "$REPORT" 2>&1
if [ "$DEVICE" = cuda ]; then
  command -v nvidia-smi > /dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv >> "$REPORT" 2>&1
  if ! "$PY" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)"; then
    log "CUDA is not available: nothing run. (Use --device cpu for the dry mode.)"
    echo "gpu_check.sh: CUDA not available; report: $REPORT" >&2
    exit 2
  fi
fi

if [ "$DEVICE" = cuda ]; then
  step tests 60 "$PY" -m pytest -q -m on_device --device cuda -p no:cacheprovider tests
  step roofline 20 "$PY" -m eval.bench_roofline --device cuda
  step bench_encode 60 "$PY" -m eval.bench_encode --device cuda --reps 5
  step bench_ekf 90 "$PY" -m eval.bench_ekf --device cuda --batch-sizes 1000,100000,1000000 \
    --modes eager,compile --dtypes float64,float32 --max-steps 200 --traj-steps 2e7 --rounds 2
  step bench_codebook 60 "$PY" -m eval.bench_codebook --device cuda --sizes 100000 1000000 --ks 64 256
else  # dry mode: every command, tiny sizes
  step tests 240 "$PY" -m pytest -q -m on_device --device cpu -p no:cacheprovider tests
  step roofline 120 "$PY" -m eval.bench_roofline --device cpu --reps 1 --mb 32
  step bench_encode 120 "$PY" -m eval.bench_encode --device cpu --ks 16 --n 100 --batch 8 --reps 1
  step bench_ekf 120 "$PY" -m eval.bench_ekf --device cpu --batch-sizes 1000 --modes eager \
    --dtypes float64,float32 --max-steps 20 --traj-steps 1e4 --filterpy-steps 200 --rounds 1 \
    --accuracy-batch 100 --accuracy-steps 20
  step bench_codebook 120 "$PY" -m eval.bench_codebook --device cpu --sizes 20000 --ks 16 --iters 2
fi

log ""
log "=== summary ($DEVICE, $(( $(date +%s) - START )) s in all)"
printf '%s' "$SUMMARY" >> "$REPORT"
echo "gpu_check.sh: $([ $FAILED -eq 0 ] && echo all steps passed || echo SOME STEPS FAILED); report: $REPORT"
exit $FAILED
