"""Markdown tables of the controlled runs of `benchmarks/training/train_controls.sh`: the network-alone validation curve
(mAP@5 / F-score every 100 steps, from each run's history.jsonl) and the pipeline validation at each run's last
step (pair-weighted AUC@5 from validation.txt, ratio 0.8 and plain NN).

    python -m benchmarks.training.summarize_controls runs/controls [bf16_s0 fp32_s0 ...]
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path


def history(run: Path) -> dict[int, dict]:
    path = run / "history.jsonl"
    if not path.exists():
        return {}
    return {d["step"]: d for d in map(json.loads, path.read_text().splitlines())}


def pipeline(run: Path) -> dict[str, float]:
    """'ratio 0.8' / 'ratio 1.0' -> weighted AUC@5 of sfmamba+poselib (and 'poselib ...' for the baseline)."""
    path = run / "validation.txt"
    out: dict[str, float] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            m = re.match(r"ratio (\S+) (\S+) .* weighted (\S+)", line)
            if m:
                out[f"{m[2]} {m[1]}"] = float(m[3])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root", type=Path)
    parser.add_argument("runs", nargs="*")
    args = parser.parse_args()
    names = args.runs or sorted(p.name for p in args.root.iterdir() if (p / "history.jsonl").exists())
    hist = {n: history(args.root / n) for n in names}
    steps = sorted({s for h in hist.values() for s in h})
    print("| step | " + " | ".join(names) + " |")
    print("| --- |" + " --- |" * len(names))
    for s in steps:
        cells = [f"{h[s]['map@5']:.1f} / {h[s]['f1']:.1f}" if s in h else "" for h in hist.values()]
        print(f"| {s} | " + " | ".join(cells) + " |")
    print()
    print("| run | last step | ratio 0.8: pruner + PoseLib | plain NN: pruner + PoseLib |")
    print("| --- | --- | --- | --- |")
    for n in names:
        p = pipeline(args.root / n)
        last = max(hist[n]) if hist[n] else "-"
        cells = [f"{p[k]:.1f}" if k in p else "-" for k in ("sfmamba+poselib 0.8", "sfmamba+poselib 1.0")]
        print(f"| {n} | {last} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
