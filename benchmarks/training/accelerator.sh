#!/usr/bin/env bash
# Training on a lent CUDA machine (the device tool's, reached for minutes at a time, with no network): installs
# sfmcli from the working tree into the Python that has torch (no download), trains from the current best
# checkpoint for MINUTES, writing checkpoints to OUT (the folder that comes back), checks on the way that the
# CUDA forward agrees with the CPU forward on a few validation pairs and times it at N = 2000 (with mamba-ssm when
# installed, and with the exact PyTorch scan), and exits cleanly when the time is up (SIGTERM: last.pt is saved).
#     MINUTES=8 OUT=$OUT bash benchmarks/training/accelerator.sh [extra sfmcli train options]
# DATA (default data) holds real/*.h5, renders.h5 and val_parts/*.h5 (build_real_pairs.sh; carry it); INIT (default
# weights/full.pt); DEVICE (default cuda; cpu for a dry run here); RESUME=1 continues OUT/run.
set -euo pipefail
MINUTES=${MINUTES:-8}
OUT=${OUT:?OUT: the folder that comes back}
DATA=${DATA:-data}
INIT=${INIT:-weights/full.pt}
DEVICE=${DEVICE:-cuda}
PY=${PYTHON:-python3}
mkdir -p "$OUT"
log() { echo "[$(date +%H:%M:%S)] $*" | tee -a "$OUT/accelerator.log"; }
if ! "$PY" -c "import sfmcli" 2>/dev/null; then
    "$PY" -m pip install --no-deps --no-build-isolation -q -e . >>"$OUT/accelerator.log" 2>&1 \
        || { log "cannot install sfmcli into $PY"; exit 2; }
fi
"$PY" - "$DEVICE" >>"$OUT/accelerator.log" 2>&1 <<'PY' || { log "the environment lacks a dependency (see above)"; exit 2; }
import importlib, sys
import torch
missing = [m for m in ("numpy", "cv2", "h5py", "numba", "click", "rich") if importlib.util.find_spec(m) is None]
if missing:
    sys.exit(f"missing: {', '.join(missing)}")
if sys.argv[1] == "cuda" and not torch.cuda.is_available():
    sys.exit("CUDA is not available")
print("torch", torch.__version__, "cuda", torch.cuda.is_available(), "mamba-ssm",
      importlib.util.find_spec("mamba_ssm") is not None)
PY
log "environment ok ($("$PY" -c 'import torch; print(torch.__version__)'))"
TRAIN=$(ls "$DATA"/real/*.h5 2>/dev/null | paste -sd, -)
[ -f "$DATA/renders.h5" ] && TRAIN="$TRAIN,$DATA/renders.h5"
VAL=$(ls "$DATA"/val_parts/*.h5 | paste -sd, -)
[ -n "$TRAIN" ] || { log "no training files in $DATA/real"; exit 2; }
"$PY" -m benchmarks.training.device_check --device "$DEVICE" --weights "$INIT" --val "$VAL" \
    --json "$OUT/device_check.json" >>"$OUT/accelerator.log" 2>&1 && log "device check: $OUT/device_check.json" \
    || log "device check failed (see the log); training anyway"
START=(--init "$INIT")
[ "${RESUME:-0}" = 1 ] && [ -f "$OUT/run/last.pt" ] && START=(--resume)
log "training for $MINUTES minutes on $DEVICE"
set +e
timeout --signal=TERM --kill-after=60 "$(awk -v m="$MINUTES" 'BEGIN {print int(m * 60)}')" \
    "$PY" -m sfmcli train --variant full "${START[@]}" --train "$TRAIN" --val "$VAL" --val-pairs 200 -o "$OUT/run" \
    --steps 200000 --batch-size "${BATCH:-32}" --num-corr "${NUM_CORR:-2000}" --lr 3e-4 --warmup 500 \
    --decay-every 20000 --geo-start 0 --geo-weight 0.5 --ratio-test-prob 0.25 --rotate-deg 15 --crop-prob 0.3 \
    --val-every 500 --checkpoint-minutes 2 --workers 2 --device "$DEVICE" --quiet "$@" >>"$OUT/accelerator.log" 2>&1
code=$?
set -e
# timeout's 124 is the planned end: the trainer caught SIGTERM and saved last.pt
[ "$code" = 0 ] || [ "$code" = 124 ] || { log "training failed with exit $code"; exit "$code"; }
[ -f "$OUT/run/last.pt" ] || { log "no checkpoint was written"; exit 1; }
log "done: $OUT/run/last.pt ($(du -h "$OUT/run/last.pt" | cut -f1))"
