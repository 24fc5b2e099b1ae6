#!/usr/bin/env bash
# Checkpoint selection on the validation collections (never on evaluation sets): the pipeline the product runs,
# `pose-eval --pairs` on the COLMAP-undistorted images of the validation collections (VAL, default the second
# column of validation_split.txt; built by build_real_pairs.sh) against the best classical pipeline (PoseLib on
# one-to-one ratio-tested matches), with ratio 0.8 and plain NN; prints AUC@5 per set and the pair-weighted mean.
#     bash benchmarks/training/validate_checkpoint.sh CKPT OUT [VAL_IMAGES=data/val_images]
# CKPT: a training checkpoint (last.pt / best.pt) or exported weights. SIFT_KEEP (default scale) is passed
# to pose-eval as --sift-keep: validate with the features the weights are meant for. SEEDS (default 0), a
# comma-separated list of PoseLib seeds: with several, each seed's lines start with "seed S:" and the unprefixed
# lines are the means over the seeds. POSE_EVAL_ARGS: more pose-eval options for every run (e.g. --no-prosac).
set -euo pipefail
CKPT=${1:?checkpoint}
OUT=${2:?output folder}
VAL=${3:-data/val_images}
SIFT_KEEP=${SIFT_KEEP:-scale}
SEEDS=${SEEDS:-0}
read -r -a EXTRA <<< "${POSE_EVAL_ARGS:-}"
SETS=${VAL_SETS:-$(grep -v '^#' "$(dirname "$0")/validation_split.txt" | awk '$1 != "retired" {print $2}' | paste -sd' ' -)}
mkdir -p "$OUT"
python -c "import sys; from sfmcli.training.train import export_weights; export_weights(sys.argv[1], sys.argv[2])" \
    "$CKPT" "$OUT/weights.pt"
for seed in ${SEEDS//,/ }; do
    suffix=$([ "$seed" = 0 ] && echo "" || echo "_s$seed")
    for name in $SETS; do
        for ratio in 0.8 1.0; do
            sfmcli pose-eval --pairs "$VAL/$name/pairs_with_gt.txt" --ratio "$ratio" --sift-keep "$SIFT_KEEP" \
                --methods poselib,sfmamba+poselib --weights "sfmamba=$OUT/weights.pt" --seed "$seed" "${EXTRA[@]}" \
                --json "$OUT/${name}_r$ratio$suffix.json" > "$OUT/${name}_r$ratio$suffix.txt"
        done
    done
done
python - "$OUT" "$SEEDS" "$SETS" <<'PY'
import json, sys
out, seeds, sets = sys.argv[1], sys.argv[2].split(","), sys.argv[3].split()
for ratio in ("0.8", "1.0"):
    per_seed = {}
    for seed in seeds:
        suffix = "" if seed == "0" else f"_s{seed}"
        for name in sets:
            d = json.load(open(f"{out}/{name}_r{ratio}{suffix}.json"))
            for method, m in d["methods"].items():
                per_seed.setdefault(method, {}).setdefault(seed, []).append((name, d["pairs"], m["auc@5"]))

    def line(method, parts):
        mean = sum(n * a for _, n, a in parts) / sum(n for _, n, _ in parts)
        return (f"ratio {ratio} {method:16s} " + "  ".join(f"{name} {a:.1f}" for name, _, a in parts)
                + f"  weighted {mean:.1f}")

    for method, by_seed in per_seed.items():
        if len(seeds) > 1:
            for seed, parts in by_seed.items():
                print(f"seed {seed}: " + line(method, parts))
        runs = list(by_seed.values())
        print(line(method, [(name, n, sum(r[i][2] for r in runs) / len(runs))
                            for i, (name, n, _) in enumerate(runs[0])]))
PY
