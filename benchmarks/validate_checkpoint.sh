#!/usr/bin/env bash
# Checkpoint selection on the validation collections (never on evaluation sets): the pipeline the product runs,
# `pose-eval --pairs` on the COLMAP-undistorted images of sceaux_castle (55 pairs) and buddha (19 pairs) from
# benchmarks/pairs_from_model.py, with ratio 0.8 and plain NN; prints AUC@5 per set and the pair-weighted mean.
#     bash benchmarks/validate_checkpoint.sh CKPT OUT [VAL_IMAGES=data/val_images]
# CKPT: a training checkpoint (last.pt / best.pt) or exported weights. SIFT_KEEP (default response) is passed
# to pose-eval as --sift-keep: validate with the features the weights are meant for.
set -euo pipefail
CKPT=${1:?checkpoint}
OUT=${2:?output folder}
VAL=${3:-data/val_images}
SIFT_KEEP=${SIFT_KEEP:-response}
mkdir -p "$OUT"
python -c "import sys; from sfmcli.training.train import export_weights; export_weights(sys.argv[1], sys.argv[2])" \
    "$CKPT" "$OUT/weights.pt"
for name in sceaux_castle buddha; do
    for ratio in 0.8 1.0; do
        sfmcli pose-eval --pairs "$VAL/$name/pairs_with_gt.txt" --ratio "$ratio" --sift-keep "$SIFT_KEEP" \
            --methods poselib,sfmamba+poselib --weights "sfmamba=$OUT/weights.pt" \
            --json "$OUT/${name}_r$ratio.json" > "$OUT/${name}_r$ratio.txt"
    done
done
python - "$OUT" <<'PY'
import json, sys
out = sys.argv[1]
for ratio in ("0.8", "1.0"):
    rows, total = {}, {}
    for name in ("sceaux_castle", "buddha"):
        d = json.load(open(f"{out}/{name}_r{ratio}.json"))
        n = d["pairs"]
        for method, m in d["methods"].items():
            rows.setdefault(method, []).append((name, n, m["auc@5"]))
    for method, parts in rows.items():
        mean = sum(n * a for _, n, a in parts) / sum(n for _, n, _ in parts)
        print(f"ratio {ratio} {method:16s} " + "  ".join(f"{name} {a:.1f}" for name, _, a in parts)
              + f"  weighted {mean:.1f}")
PY
