#!/usr/bin/env bash
# The pose and homography tables of the model card, in one go: the shipped weights (full and
# baseline) against OpenCV's RANSAC, MAGSAC++, GC-RANSAC and PoseLib on real photos (fountain-P11: its 40 pairs, a
# wide-baseline split with camera gaps of 4 to 10, and 500 keypoints per image), on the held-out rendered split
# and on the bundled example scene. JSON per run in OUT; `python -m benchmarks.reproduce.summarize OUT` prints the tables.
#
#   bash benchmarks/reproduce/evaluate_weights.sh OUT [DATA=../shared/data] [VAL=data/val.h5]
set -euo pipefail
out=${1:?usage: evaluate_weights.sh OUT [DATA] [VAL]}
data=${2:-../shared/data}
val=${3:-data/val.h5}
mkdir -p "$out"
nets=sfmamba,sfmamba+magsac,sfmamba+gc-ransac,sfmamba+poselib,baseline,baseline+magsac,baseline+gc-ransac,baseline+poselib
all=ransac,magsac,gc-ransac,poselib,$nets
fountain=$data/fountain-P11
run() { local name=$1; shift; echo "== $name: sfmcli pose-eval $*" >&2; sfmcli pose-eval "$@" --json "$out/$name.json" > "$out/$name.txt"; }
run fountain_r08 --pairs "$fountain/pairs_with_gt.txt" --ratio 0.8 --methods "$all"
run fountain_nn --pairs "$fountain/pairs_with_gt.txt" --ratio 1.0 --methods "$all"
run fountain_wide_r08 --cameras "$fountain/cameras.txt" --min-gap 4 --ratio 0.8 --methods "$all"
run fountain_wide_nn --cameras "$fountain/cameras.txt" --min-gap 4 --ratio 1.0 --methods "$all"
run fountain_500kp_r08 --pairs "$fountain/pairs_with_gt.txt" --max-keypoints 500 --ratio 0.8 --methods "$all"
run scene_r08 --pairs examples/scene/pairs_with_gt.txt --ratio 0.8 --methods "$all"
if [ -f "$val" ]; then
    run val_nn --hdf5 "$val" --limit 100 --methods "$all"
fi
# homographies: the generated HPatches-layout set of docs/commands/hpatches-eval.md
[ -d "$out/hp" ] || sfmcli synth hpatches -o "$out/hp" --sequences 4 --seed 0 > /dev/null
echo "== hpatches: sfmcli hpatches-eval $out/hp" >&2
sfmcli hpatches-eval "$out/hp" --methods ransac,magsac,gc-ransac,poselib,sfmamba,sfmamba+magsac,sfmamba+poselib,baseline,baseline+magsac \
    --json "$out/hpatches.json" > "$out/hpatches.txt"
