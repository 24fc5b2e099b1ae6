"""The pruner on an accelerator against the CPU: its inlier probabilities and kept / dropped decisions on the first
validation pairs, and the batch-1 forward time at N = 2000, with mamba-ssm's scan (when installed) and with the
exact PyTorch scan. Run by benchmarks/training/accelerator.sh; on a CPU-only machine (`--device cpu`) it compares
the CPU with itself, which is the dry run of the script.

    python -m benchmarks.training.device_check --device cuda --weights weights/full.pt --val V1.h5,V2.h5
        [--pairs 5] [--n 2000] [--repeats 20] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--weights", default="weights/full.pt")
    parser.add_argument("--val", required=True, help="Comma-separated OANet-layout files.")
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--n", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    import numpy as np
    import torch

    from sfmcli.model import ssm
    from sfmcli.pruner import Pruner
    from sfmcli.side_info import item_side_features
    from sfmcli.training.data import OANetFiles

    data = OANetFiles(args.val)
    cpu, dev = Pruner(args.weights, "cpu"), Pruner(args.weights, args.device)
    agreement = []
    for i in range(min(args.pairs, len(data))):
        item = data[i]
        x = item["xs"][: args.n]
        side = item_side_features(cpu.cfg.side_info, item)
        side = None if side is None else side[: args.n]
        a, b = cpu.predict(x, side=side), dev.predict(x, side=side)
        keep_a, keep_b = (a.prob >= 0.5) | a.verified, (b.prob >= 0.5) | b.verified
        agreement.append({"pair": i, "n": len(x), "max_prob_diff": float(np.abs(a.prob - b.prob).max()),
                          "decisions_differ": int((keep_a != keep_b).sum())})

    rng = np.random.default_rng(0)
    x = rng.normal(0, 0.5, (args.n, 4)).astype(np.float32)
    side = rng.normal(0, 0.5, (args.n, cpu.cfg.side_channels)).astype(np.float32) if cpu.cfg.side_channels else None

    def timed() -> float:
        dev.predict(x, side=side)
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        times = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            dev.predict(x, side=side)
            if args.device.startswith("cuda"):
                torch.cuda.synchronize()
            times.append((time.perf_counter() - start) * 1000.0)
        return float(np.median(times))

    timing = {"default": timed()}
    if ssm._cuda_scan is not None:  # again without mamba-ssm's kernel
        saved, ssm._cuda_scan = ssm._cuda_scan, None
        try:
            timing["pytorch_scan"] = timed()
        finally:
            ssm._cuda_scan = saved
    report = {"device": args.device, "torch": torch.__version__,
              "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
              "mamba_ssm": ssm._cuda_scan is not None, "n": args.n, "forward_ms": timing, "agreement": agreement}
    print(json.dumps(report, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
