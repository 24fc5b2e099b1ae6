#!/usr/bin/env bash
# The long run of issue 35: from weights/full.pt, every labelled training collection (DATA/real/*.h5) plus the
# renders when built (DATA/renders.h5), with camera rotations and crops, validated every 500 steps on
# DATA/val_parts/*.h5; one process of THREADS threads (default 1, so the dataset build can use the other core).
# The first call starts RUN (default runs/long); every later call resumes it (--resume accepts a longer --train
# list, so collections labelled since join the run). TRAIN (default: the files above) fixes the list, e.g. for two
# runs compared on the same data; SIDE (default none) is the side information (`sfmcli train --side`), whose run
# starts from the same weights with the widened input layer.
# A run's state travels between machines in benchmarks/training/state/NAME.pt (NAME = RUN's folder name, committed
# with `bash benchmarks/training/train_long.sh --save RUN`): a new RUN starts from it and resumes the run there.
#     bash benchmarks/training/train_long.sh [RUN] [extra sfmcli train options]
#     bash benchmarks/training/train_long.sh --save [RUN]
set -euo pipefail
STATES="$(dirname "$0")/state"
if [ "${1:-}" = "--save" ]; then
    RUN=${2:-runs/long}
    mkdir -p "$STATES"
    cp "$RUN/last.pt" "$STATES/$(basename "$RUN").pt.tmp" && mv "$STATES/$(basename "$RUN").pt.tmp" \
        "$STATES/$(basename "$RUN").pt"
    [ -f "$RUN/history.jsonl" ] && cp "$RUN/history.jsonl" "$STATES/$(basename "$RUN").history.jsonl"
    exit 0
fi
RUN=${1:-runs/long}
shift $(( $# < 1 ? $# : 1 ))
if [ ! -f "$RUN/last.pt" ] && [ -f "$STATES/$(basename "$RUN").pt" ]; then
    mkdir -p "$RUN"
    cp "$STATES/$(basename "$RUN").pt" "$RUN/last.pt"
fi
DATA=${DATA:-data}
if [ -z "${TRAIN:-}" ]; then
    TRAIN=$(ls "$DATA"/real/*.h5 | paste -sd, -)
    [ -f "$DATA/renders.h5" ] && TRAIN="$TRAIN,$DATA/renders.h5"
fi
VAL=$(ls "$DATA"/val_parts/*.h5 | paste -sd, -)
START=(--init weights/full.pt)
[ -f "$RUN/last.pt" ] && START=(--resume)
[ -n "${SIDE:-}" ] && START+=(--side "$SIDE")
# lr 1e-4: at 3e-4 the fine-tuning from full.pt fell after step 1500 (docs/history.md, 2026-12-25)
exec sfmcli train --variant full "${START[@]}" --train "$TRAIN" --val "$VAL" --val-pairs 200 -o "$RUN" \
    --steps 20000 --batch-size 4 --num-corr 1000 --lr 1e-4 --warmup 100 --decay-every 4000 \
    --geo-start 300 --geo-weight 0.5 --ratio-test-prob 0.25 --rotate-deg 15 --crop-prob 0.3 --val-every 500 \
    --checkpoint-minutes 5 --workers 0 --threads "${THREADS:-1}" --quiet "$@"
