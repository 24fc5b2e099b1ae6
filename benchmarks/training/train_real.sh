#!/usr/bin/env bash
# Fine-tuning on real pairs (benchmarks/training/build_real_pairs.sh) mixed with renders, as shipped in weights/.
#     bash benchmarks/training/train_real.sh VARIANT RUN_DIR [MIX] [extra sfmcli train options, e.g. --resume]
# MIX: "real+renders" (default), "real", or "real+variety+renders" (plus DATA/variety/*/*.h5, build_variety.sh). Data in DATA (default data; rebuild: build_real_pairs.sh DATA; renders:
# sfmcli synth dataset -o DATA/renders.h5 --pairs 400 --seed 0, with the same --sift-keep as the real pairs).
# INIT (default weights/VARIANT.pt) is the starting checkpoint. RANKS (default 2) data-parallel processes of one
# thread each (torchrun, gloo), each with its own batch of 4: on 2 cores they gave 2.5-2.9x the samples per second
# of one process with one thread, and one process with two threads was slower than one (2026-12-17); RANKS=1 is
# the recipe of the shipped weights.
set -euo pipefail
VARIANT=${1:?variant}
RUN=${2:?run folder}
MIX=${3:-real+renders}
shift $(( $# < 3 ? $# : 3 ))
DATA=${DATA:-data}
INIT=${INIT:-weights/$VARIANT.pt}
REAL=$(ls "$DATA"/real/*.h5 | paste -sd, -)
VAL=$(ls "$DATA"/val_parts/*.h5 | paste -sd, -)
case "$MIX" in
    real+renders) TRAIN="$REAL,$DATA/renders.h5" ;;
    real) TRAIN="$REAL" ;;
    real+variety+renders) TRAIN="$REAL,$(ls "$DATA"/variety/*/*.h5 | paste -sd, -),$DATA/renders.h5" ;;
    *) echo "unknown mix $MIX" >&2; exit 2 ;;
esac
RANKS=${RANKS:-2}
if [ "$RANKS" -gt 1 ]; then
    LAUNCH=(torchrun --standalone --nproc-per-node "$RANKS" "$(command -v sfmcli)")
else
    LAUNCH=(sfmcli)
fi
"${LAUNCH[@]}" train --variant "$VARIANT" --init "$INIT" --train "$TRAIN" \
    --val "$VAL" --val-pairs 200 -o "$RUN" \
    --steps 20000 --batch-size 4 --num-corr 1000 --lr 3e-4 --warmup 100 --decay-every 4000 \
    --geo-start 300 --geo-weight 0.5 --ratio-test-prob 0.25 --val-every 250 --checkpoint-minutes 5 \
    --workers 0 --threads 1 --quiet "$@"
