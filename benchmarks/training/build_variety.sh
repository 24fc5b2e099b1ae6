#!/usr/bin/env bash
# More samples from the same reconstructions (issue 20, section 2): every training collection's model (made by
# build_real_pairs.sh in RECON, default OUT/recon) labelled again under other extraction and selection settings,
# one file per setting and collection in OUT/variety/<setting>/<name>.h5. The validation collections are never
# touched. A sample is a pair under one setting; the labels are the same cameras'. Image order and ratio-filtered
# inputs need no files: `train` swaps the images at random and reduces --ratio-test-prob of the pairs to their
# ratio-tested matches. Every step resumes; rerun after an interruption.
#     bash benchmarks/training/build_variety.sh [PHOTOS] [OUT] [SETTING ...]
set -euo pipefail
PHOTOS=${1:-../shared/data/train_photos}
OUT=${2:-data}
shift $(( $# < 2 ? $# : 2 ))
VAL=${VAL:-$(grep -v '^#' "$(dirname "$0")/validation_split.txt" | awk '{print $2}' | paste -sd' ' -)}
WORKERS=${WORKERS:-2}
RECON=${RECON:-$OUT/recon}
declare -A SETTINGS=(
    [kp1000]="--max-keypoints 1000"
    [kp4000]="--max-keypoints 4000"
    [response]="--sift-keep response"
    [scale0.6]="--image-scale 0.6"
    [wide]="--min-covisible 20 --max-pairs-per-image 40 --seed 1 --image-scale 0.8"
)
NAMES=("$@")
[ ${#NAMES[@]} -gt 0 ] || NAMES=(kp1000 kp4000 response scale0.6 wide)
for setting in "${NAMES[@]}"; do
    [ -n "${SETTINGS[$setting]:-}" ] || { echo "unknown setting $setting (${!SETTINGS[*]})" >&2; exit 2; }
    mkdir -p "$OUT/variety/$setting"
    for dir in "$PHOTOS"/*/; do
        name=$(basename "$dir")
        case " $VAL " in *" $name "*) continue ;; esac
        [ -d "$RECON/$name/sparse/0" ] || continue
        # shellcheck disable=SC2086
        sfmcli dataset from-model "$RECON/$name/sparse" --images "$dir" --output "$OUT/variety/$setting/$name.h5" \
            --workers "$WORKERS" --quiet ${SETTINGS[$setting]} || echo "$setting/$name: no pairs"
    done
done
