#!/usr/bin/env bash
# Real-photo training pairs: each collection of PHOTOS (default ../shared/data/train_photos) is reconstructed with
# COLMAP's own pipeline (benchmarks/training/reconstruct_collections.py), then `sfmcli dataset from-model` labels its pairs.
# Collections in POSES (default kitti_seq1) carry KITTI's calib.txt and poses.txt: their points are triangulated at
# those poses (reconstruct_known_camera.py --kitti-poses), so their labels are real ground truth. Collections marked
# "retired" in validation_split.txt are neither reconstructed nor labelled.
# Validation collections (VAL, default the second column of validation_split.txt) go to OUT/val_parts/<name>.h5,
# the rest to OUT/real/<name>.h5; the validation collections' undistorted images and pseudo ground truth
# (pairs_from_model.py, at most 60 pairs each) go to OUT/val_images/<name>. SIFT_KEEP (default scale, the product's
# default) is passed as --sift-keep; RECON (default OUT/recon) is where
# the models are made or found, so one set of reconstructions serves both feature rules. KNOWN (default
# none; e.g. "kitti:kitti-odometry-00") lists collections whose camera COLMAP cannot determine: they are reconstructed
# again with that known camera held fixed (reconstruct_known_camera.py, RECON/<name>.known), and that model labels them.
# Collections go one at a time, validation collections first, each reconstructed and then labelled at once, so that
# training can start on the first ones while the rest are built. Every step resumes; rerun after an interruption.
#     bash benchmarks/training/build_real_pairs.sh [PHOTOS] [OUT]
set -euo pipefail
PHOTOS=${1:-../shared/data/train_photos}
OUT=${2:-data}
SPLIT="$(dirname "$0")/validation_split.txt"
VAL=${VAL:-$(grep -v '^#' "$SPLIT" | awk '$1 != "retired" {print $2}' | paste -sd' ' -)}
RETIRED=$(grep -v '^#' "$SPLIT" | awk '$1 == "retired" {print $2}' | paste -sd' ' -)
WORKERS=${WORKERS:-1}
SIFT_KEEP=${SIFT_KEEP:-scale}
RECON=${RECON:-$OUT/recon}
POSES=${POSES:-kitti_seq1}
for name in $POSES; do
    [ -d "$RECON/$name.known/sparse/0" ] || python -m benchmarks.training.reconstruct_known_camera "$PHOTOS/$name" \
        --work "$RECON/$name.known" --kitti-calib "$PHOTOS/$name/calib.txt" --kitti-poses "$PHOTOS/$name/poses.txt"
done
KNOWN=${KNOWN:-}
mkdir -p "$OUT/real" "$OUT/val_parts"
ALL=$(for dir in "$PHOTOS"/*/; do basename "$dir"; done)
ORDER="$VAL $(for name in $ALL; do case " $VAL " in *" $name "*) ;; *) echo "$name" ;; esac; done)"
for name in $ORDER; do
    dir="$PHOTOS/$name"
    case " $RETIRED " in *" $name "*) echo "$name: retired, skipped"; continue ;; esac
    case " $POSES " in *" $name "*) ;; *)
        python "$(dirname "$0")/reconstruct_collections.py" "$PHOTOS" --work "$RECON" --only "$name" ;;
    esac
    for entry in $KNOWN; do
        [ "${entry%%:*}" = "$name" ] && [ ! -d "$RECON/$name.known/sparse/0" ] && \
            python -m benchmarks.training.reconstruct_known_camera "$dir" --work "$RECON/$name.known" \
                --camera "${entry#*:}"
    done
    model="$RECON/$name/sparse"
    [ -d "$RECON/$name.known/sparse/0" ] && model="$RECON/$name.known/sparse"
    [ -d "$model/0" ] || { echo "$name: no model, skipped"; continue; }
    case " $VAL " in *" $name "*) target="$OUT/val_parts/$name.h5" ;; *) target="$OUT/real/$name.h5" ;; esac
    [ -f "$target" ] || sfmcli dataset from-model "$model" --images "$dir" --output "$target" \
        --workers "$WORKERS" --sift-keep "$SIFT_KEEP" || echo "$name: no pairs"
    case " $VAL " in *" $name "*)
        [ -f "$OUT/val_images/$name/pairs_with_gt.txt" ] || python -m benchmarks.training.pairs_from_model \
            "$model" --images "$dir" --out "$OUT/val_images/$name" --max-pairs 60 ;;
    esac
done
