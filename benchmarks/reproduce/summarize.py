"""Markdown tables from the pose-eval JSON files that benchmarks/reproduce/evaluate_weights.sh writes.

    python -m benchmarks.reproduce.summarize OUT
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def cell(summary: dict, keys: tuple[str, ...], digits: int = 1) -> str:
    return " / ".join("-" if summary.get(k) is None else f"{summary[k]:.{digits}f}" for k in keys)


def main(folder: str) -> None:
    for path in sorted(Path(folder).glob("*.json")):
        data = json.loads(path.read_text())
        if "methods" not in data:  # not a pose-eval / hpatches-eval file (e.g. a bench result)
            continue
        print(f"\n**{path.stem}** ({data['pairs']} pairs)\n")
        if any("acc@3" in s for s in data["methods"].values()):  # hpatches-eval
            print("| method | @3 / @5 / @10 px | i: @3 / @5 / @10 | v: @3 / @5 / @10 | failures | ms/pair |")
            print("| --- | --- | --- | --- | --- | --- |")
            acc = ("acc@3", "acc@5", "acc@10")
            for name, s in data["methods"].items():
                print(f"| {name} | {cell(s, acc)} | {cell(s['i'], acc)} | {cell(s['v'], acc)} "
                      f"| {s['failures']} | {cell(s, ('time_ms',), 0)} |")
            continue
        print("| method | AUC@5/10/20 | mAP@5/10/20 | median deg | P / R / F1 | ms/pair |")
        print("| --- | --- | --- | --- | --- | --- |")
        for name, s in data["methods"].items():
            print(f"| {name} | {cell(s, ('auc@5', 'auc@10', 'auc@20'))} | {cell(s, ('map@5', 'map@10', 'map@20'))} "
                  f"| {cell(s, ('median_err_deg',), 2)} | {cell(s, ('precision', 'recall', 'f1'))} "
                  f"| {cell(s, ('time_ms',), 0)} |")


if __name__ == "__main__":
    main(sys.argv[1])
