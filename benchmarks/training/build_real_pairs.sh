#!/usr/bin/env bash
# Real-photo training pairs: each collection of PHOTOS (default ../shared/data/train_photos) is reconstructed with
# COLMAP's own pipeline (benchmarks/training/reconstruct_collections.py), then `sfmcli dataset from-model` labels its pairs.
# Validation collections (VAL, default sceaux_castle and buddha) go to OUT/val_real.h5, the rest to
# OUT/real/<name>.h5. SIFT_KEEP (default response) is passed as --sift-keep; RECON (default OUT/recon) is where
# the models are made or found, so one set of reconstructions serves both feature rules. Every step resumes;
# rerun after an interruption.
#     bash benchmarks/training/build_real_pairs.sh [PHOTOS] [OUT]
set -euo pipefail
PHOTOS=${1:-../shared/data/train_photos}
OUT=${2:-data}
VAL=${VAL:-sceaux_castle buddha}
WORKERS=${WORKERS:-1}
SIFT_KEEP=${SIFT_KEEP:-response}
RECON=${RECON:-$OUT/recon}
python "$(dirname "$0")/reconstruct_collections.py" "$PHOTOS" --work "$RECON"
mkdir -p "$OUT/real" "$OUT/val_parts"
for dir in "$PHOTOS"/*/; do
    name=$(basename "$dir")
    [ -d "$RECON/$name/sparse/0" ] || { echo "$name: no model, skipped"; continue; }
    case " $VAL " in *" $name "*) target="$OUT/val_parts/$name.h5" ;; *) target="$OUT/real/$name.h5" ;; esac
    sfmcli dataset from-model "$RECON/$name/sparse" --images "$dir" --output "$target" --workers "$WORKERS" \
        --sift-keep "$SIFT_KEEP" \
        || echo "$name: no pairs"
done
