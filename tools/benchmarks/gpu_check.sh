#!/usr/bin/env bash
# The GPU checks of issue 22 in one script (under 8 minutes on one H100 at reference size is the target):
#   1. data: the synthetic `tiny` dataset (2 scenes x 10 keyframes, 1600 x 900 cameras) and its infos;
#   2. `ddeval benchmark` of the DiffusionDrive config on its real frames: fp32, fp16 autocast (the deformable
#      aggregation and the DDIM arithmetic stay fp32 inside the plugins), each with and without torch.compile of
#      the backbone and FPN: FPS and the per-module tables (goal: >= 16 FPS on one H100);
#   3. CUDA vs CPU on the same weights, frames and start noise: plan, scores and detections, fp32 and fp16;
#   4. 20 iterations of `ddeval train` with AMP on one repeated sample: loss finite and falling;
#   5. `ddeval test` on the device and on the CPU with the trained weights: the same plans.
# Without a GPU, `--device cpu` runs every step on the CPU (`--size tiny`: the CPU-scale configs), so that the
# script itself is checked; the CPU-vs-device comparisons are then CPU against CPU (fp16 autocast on the CPU).
#
#   bash tools/benchmarks/gpu_check.sh [--device cuda|cpu] [--size reference|tiny] [--out DIR] [--iters N]
#                                      [--warmup N] [--from STEP]   (--from 4: steps 4-5 only, same --out)
#   (environment: PYTHON, THREADS=N torch threads, CLOCK=thread-cpu for the CPU benchmarks)
set -euo pipefail

usage() { echo "usage: bash tools/benchmarks/gpu_check.sh [--device cuda|cpu] [--size reference|tiny] [--out DIR]" \
               "[--iters N] [--warmup N] [--from STEP]"; }
DEVICE=cuda SIZE=reference OUT=work/gpu_check ITERS=20 WARMUP=5 FROM=1 THREADS=${THREADS:-}
while [ $# -gt 0 ]; do
  case "$1" in
    --device) DEVICE=$2; shift 2 ;;
    --size) SIZE=$2; shift 2 ;;
    --out) OUT=$2; shift 2 ;;
    --iters) ITERS=$2; shift 2 ;;
    --warmup) WARMUP=$2; shift 2 ;;
    --from) FROM=$2; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    *) echo "gpu_check.sh: error: unknown option $1 (expected --device, --size, --out, --iters, --warmup, --from)" >&2
       usage >&2; exit 2 ;;
  esac
done
case "$DEVICE" in cpu|cuda) ;; *) echo "gpu_check.sh: error: --device: expected cpu or cuda, found $DEVICE" >&2; exit 2 ;; esac
case "$FROM" in [1-5]) ;; *) echo "gpu_check.sh: error: --from: expected a step 1-5, found $FROM" >&2; exit 2 ;; esac
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
PY=${PYTHON:-$ROOT/.venv/bin/python}
[ -x "$PY" ] || PY=python
DDEVAL=("$PY" -m ddeval --quiet)
CHECK=("$PY" "$ROOT/tools/benchmarks/device_check.py")
FRESH=(--set model.det_anchors=None --set model.map_anchors=None --set model.motion_anchors=None
       --set model.plan_anchors=None --set model.init_from=none)
case "$SIZE" in
  reference) DD=$ROOT/configs/diffusiondrive_small_stage2.py; FRESH+=(--set model.pretrained=None) ;;
  tiny) DD=$ROOT/configs/tiny_stage2_diffusiondrive.py ;;
  *) echo "gpu_check.sh: error: --size: expected reference or tiny, found $SIZE" >&2; exit 2 ;;
esac
THREAD_ARGS=(); [ -n "$THREADS" ] && THREAD_ARGS=(--threads "$THREADS")
# CLOCK=thread-cpu (with THREADS=1) times the CPU benchmarks by the main thread's CPU time (a shared machine)
CLOCK_ARGS=(); [ -n "${CLOCK:-}" ] && CLOCK_ARGS=(--clock "$CLOCK")
mkdir -p "$OUT"
START=$(date +%s)
step() { echo; echo "== [$(( $(date +%s) - START )) s] $*"; }
runs() { [ "$FROM" -le "$1" ] || { echo "(skipped: --from $FROM)"; false; }; }  # step $1 runs unless --from is later

step "machine"
date -u; uptime
"$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, \
'device', torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'none')"
[ "$DEVICE" = cuda ] && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv || true

step "1. data: synthetic tiny dataset and infos in $OUT"
if [ ! -f "$OUT/infos/val.pkl" ]; then
  "${DDEVAL[@]}" make-synthetic --preset tiny --out "$OUT/synthetic" --workers 2 --overwrite
  "${DDEVAL[@]}" create-data --dataroot "$OUT/synthetic" --version v1.0-mini --out "$OUT/infos" --overwrite
fi

step "2. ddeval benchmark $(basename "$DD") on $DEVICE: fp32 / fp16, eager / compiled"
if runs 2; then
  for variant in fp32 fp16 compiled_fp32 compiled_fp16; do
    extra=()
    case $variant in *fp16) extra+=(--amp --amp-dtype float16) ;; esac
    case $variant in compiled*) extra+=(--compile) ;; esac
    "${DDEVAL[@]}" benchmark "$DD" "${FRESH[@]}" --data "$OUT/infos" --device "$DEVICE" --iters "$ITERS" \
      --warmup "$WARMUP" "${THREAD_ARGS[@]}" "${CLOCK_ARGS[@]}" "${extra[@]}" --out "$OUT/bench_$variant.json" --overwrite
  done
  "${CHECK[@]}" fps "$OUT"/bench_fp32.json "$OUT"/bench_fp16.json "$OUT"/bench_compiled_fp32.json \
    "$OUT"/bench_compiled_fp16.json
fi

step "3. $DEVICE vs CPU: same weights, frames and start noise"
if runs 3; then
  "${CHECK[@]}" agree "$DD" "${FRESH[@]}" --device "$DEVICE" --data "$OUT/infos" --frames 3
fi

step "4. ddeval train, 20 iterations on $DEVICE with AMP on one repeated sample"
if runs 4; then
  "${CHECK[@]}" train-config "$DD" "${FRESH[@]}" --infos "$OUT/infos" --out "$OUT/train_check.py"
  "${DDEVAL[@]}" train "$OUT/train_check.py" --work-dir "$OUT/train" --device "$DEVICE" --overwrite "${THREAD_ARGS[@]}"
  "${CHECK[@]}" loss-falls "$OUT/train/log.jsonl"
fi

step "5. ddeval test on $DEVICE and on the CPU with the trained weights (noise drawn on the CPU generator)"
if runs 5; then
  "${DDEVAL[@]}" test "$OUT/train_check.py" --checkpoint "$OUT/train" --data "$OUT/infos" --device "$DEVICE" \
    --out "$OUT/test_$DEVICE.json" --overwrite "${THREAD_ARGS[@]}"
  "${DDEVAL[@]}" test "$OUT/train_check.py" --checkpoint "$OUT/train" --data "$OUT/infos" --device cpu \
    --out "$OUT/test_cpu_ref.json" --overwrite "${THREAD_ARGS[@]}"
  "${CHECK[@]}" plans-equal "$OUT/test_$DEVICE.json" "$OUT/test_cpu_ref.json" --tol 1e-3
fi

step "done in $(( $(date +%s) - START )) s: tables in $OUT/bench_*.md"
