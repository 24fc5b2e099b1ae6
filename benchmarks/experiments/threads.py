"""`sfmcli match` wall time with 1 and 2 torch threads and the default (sfmcli.threads: the free cores), as the
machine is and with extra busy processes beside it; the runs of one load are interleaved. Prints one line per
load and setting: median and range of the wall time and of the pruning stage, and the load average.

Usage: python -m benchmarks.experiments.threads IMG1 IMG2 [--repeats 5] [--busy 0,1,2] [--prune auto|always]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SPIN = "while True: pass"


def run_once(img1: str, img2: str, threads: str | None, out: Path, prune: str) -> tuple[float, float]:
    """(wall s, pruning ms, 0 where the gate settled the pair) of one `sfmcli match --prune PRUNE` run."""
    argv = [sys.executable, "-m", "sfmcli", "match", img1, img2, "-q", "--json", str(out), "--prune", prune]
    if threads:
        argv += ["--threads", threads]
    t = time.perf_counter()
    subprocess.run(argv, check=True, capture_output=True)
    wall = time.perf_counter() - t
    timings = json.loads(out.read_text())["timings_ms"]
    return wall, float(timings.get("pruning", 0.0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("img1")
    parser.add_argument("img2")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--busy", default="0,1,2", help="Extra busy (spinning) processes, comma-separated counts.")
    parser.add_argument("--prune", default="auto", choices=["auto", "always"], help="match's --prune.")
    args = parser.parse_args()
    settings = ["1", "2", None]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "m.json"
        run_once(args.img1, args.img2, "1", out, args.prune)  # warm the caches (numba, files)
        for busy in (int(b) for b in args.busy.split(",")):
            spinners = [subprocess.Popen([sys.executable, "-c", SPIN]) for _ in range(busy)]
            try:
                time.sleep(0.5)
                results: dict[str | None, list[tuple[float, float]]] = {s: [] for s in settings}
                load = []
                for _ in range(args.repeats):
                    for s in settings:
                        load.append(os.getloadavg()[0])
                        results[s].append(run_once(args.img1, args.img2, s, out, args.prune))
            finally:
                for p in spinners:
                    p.kill()
                    p.wait()
            for s in settings:
                wall = [r[0] for r in results[s]]
                prune = [r[1] for r in results[s]]
                print(f"busy +{busy}  threads {s or 'auto':>4}: wall {statistics.median(wall):.2f} s "
                      f"({min(wall):.2f}-{max(wall):.2f}), prune {statistics.median(prune):.0f} ms "
                      f"({min(prune):.0f}-{max(prune):.0f}); load average {min(load):.1f}-{max(load):.1f}",
                      flush=True)


if __name__ == "__main__":
    main()
