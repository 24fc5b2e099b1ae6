#!/usr/bin/env bash
# Controlled fine-tuning runs (STEPS, default 1000, on train_real.sh's schedule) from the shipped weights on
# largest-scale data (DATA, default data/scale, from build_real_pairs.sh with SIFT_KEEP=scale), validated every
# 100 steps (network alone) and at the end with the product's pipeline (validate_checkpoint.sh).
# Each NAME changes one thing against bf16_s0:
#     bf16_s0    bf16 autocast, seed 0, stage 2's input weights detached, real pairs + renders (the reference)
#     bf16_s1    seed 1 (seed noise)
#     fp32_s0    fp32 (the bf16 curve check)
#     attach     stage 2's input weights attached to stage 1's graph
#     real_only  real pairs alone, no renders
#     no_swap    without the random swap of the two images (--no-augment)
#     baseline   the baseline variant (from weights/baseline.pt)
#     ratio      the ratio-test value as a fifth input (--side ratio; its weights start at zero, see train --init)
#     bash benchmarks/training/train_controls.sh ROOT NAME [NAME...]      # ROOT/NAME is each run folder; reruns resume
set -euo pipefail
ROOT=${1:?run root}
shift
export DATA=${DATA:-data/scale}
STEPS=${STEPS:-1000}
here=$(dirname "$0")
for name in "$@"; do
    variant=full mix=real+renders extra=(--precision bf16 --seed 0)
    case "$name" in
        bf16_s0) ;;
        bf16_s1) extra=(--precision bf16 --seed 1) ;;
        fp32_s0) extra=(--precision fp32 --seed 0) ;;
        attach) extra+=(--attach-weights) ;;
        real_only) mix=real ;;
        no_swap) extra+=(--no-augment) ;;
        baseline) variant=baseline ;;
        ratio) extra+=(--side ratio) ;;
        *) echo "unknown run $name" >&2; exit 2 ;;
    esac
    run="$ROOT/$name"
    resume=()
    [ -f "$run/last.pt" ] && resume=(--resume)
    bash "$here/train_real.sh" "$variant" "$run" "$mix" "${extra[@]}" --val-every 100 --steps "$STEPS" \
        "${resume[@]}"
    SIFT_KEEP=scale bash "$here/validate_checkpoint.sh" "$run/last.pt" "$run/validation" > "$run/validation.txt"
done
