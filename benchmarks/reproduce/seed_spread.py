"""How much of a difference between two methods is the robust estimators' own randomness: `sfmcli pose-eval`
run with several --seed values (a non-zero seed shuffles the input of OpenCV's USAC estimators, whose samples
otherwise depend only on the order of the matches), then the mean, min and max of AUC@5/10/20 per method.

    python -m benchmarks.reproduce.seed_spread OUT --seeds 0,1,2,3,4 -- --pairs pairs_with_gt.txt --ratio 0.8 \
        --methods gc-ransac,sfmamba+gc-ransac
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", help="Folder for the per-seed JSON files.")
    parser.add_argument("--seeds", default="0,1,2,3,4")
    argv = sys.argv[1:]
    split = argv.index("--") if "--" in argv else len(argv)
    args, extra = parser.parse_args(argv[:split]), argv[split + 1:]  # after "--": the pose-eval options
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = []
    for seed in (int(s) for s in args.seeds.split(",")):
        path = out / f"seed{seed}.json"
        subprocess.run([sys.executable, "-m", "sfmcli", "pose-eval", *extra, "--seed", str(seed), "--json",
                        str(path)], check=True, stdout=subprocess.DEVNULL)
        runs.append(json.loads(path.read_text())["methods"])
    keys = ("auc@5", "auc@10", "auc@20")
    print(f"{len(runs)} seeds ({args.seeds}): mean [min, max] over seeds\n")
    print("| method | " + " | ".join(k.upper() for k in keys) + " |")
    print("| --- |" + " --- |" * len(keys))
    for name in runs[0]:
        cells = []
        for k in keys:
            v = np.array([r[name][k] for r in runs])
            cells.append(f"{v.mean():.1f} [{v.min():.1f}, {v.max():.1f}]")
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
