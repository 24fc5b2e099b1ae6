"""One forward against another on real pairs: the pruner's probabilities and CPU time per forward of this checkout
(or of the checkout at --code), saved with --save and compared with an earlier save with --against: the largest
and the 99.9 % probability difference, the share of matches off by more than 1e-4, and how many kept / dropped
decisions (probability >= 0.5) differ.

    python -m benchmarks.experiments.forward_agreement --pairs ../shared/data/fountain-P11/pairs_with_gt.txt \
        --code /tmp/before --save before.npz
    python -m benchmarks.experiments.forward_agreement --pairs ... --save after.npz --against before.npz

Matches as `bf16_agreement` makes them (SIFT --max-keypoints, nearest neighbours at --ratio, default 1.0: plain
NN); one torch thread by default (--threads), fp32, the shipped weights of the checkout that runs.
SFMCLI_KERNELS=torch runs the PyTorch route of the same checkout.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--code", help="Import sfmcli from this checkout instead of this one.")
    parser.add_argument("--save", required=True, help="Write the probabilities and times here (.npz).")
    parser.add_argument("--against", help="An earlier --save to compare with.")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--warmup", type=int, default=3)
    args, rest = parser.parse_known_args()
    if args.code:
        sys.path.insert(0, args.code)
    import torch

    from benchmarks.experiments.bf16_agreement import real_pairs
    from benchmarks.pair_args import add_pair_args
    from sfmcli.pruner import Pruner

    pair_parser = argparse.ArgumentParser()
    add_pair_args(pair_parser, ratio=1.0)
    pair_args = pair_parser.parse_args(rest)
    torch.set_num_threads(args.threads)
    model = Pruner(device="cpu", precision="fp32").model
    pairs = list(real_pairs(pair_parser, pair_args))
    probs, cpu_ms = {}, []
    with torch.inference_mode():
        for _, x in pairs[:args.warmup]:
            model({"x": torch.from_numpy(x)[None]})
        for name, x in pairs:
            start = time.process_time()
            probs[name] = model({"x": torch.from_numpy(x)[None]})["prob"][0].numpy()
            cpu_ms.append((time.process_time() - start) * 1e3)
    np.savez(args.save, names=np.array(list(probs)), cpu_ms=np.array(cpu_ms), **{f"p{i}": p for i, p in
                                                                              enumerate(probs.values())})
    sizes = [len(x) for _, x in pairs]
    print(f"{len(pairs)} pairs, mean N {np.mean(sizes):.0f}: {np.mean(cpu_ms):.1f} CPU-ms per forward "
          f"({args.threads} thread{'s' if args.threads > 1 else ''})")
    if args.against:
        ref = np.load(args.against)
        if list(ref["names"]) != list(probs):
            parser.error("--against holds other pairs")
        other = [ref[f"p{i}"] for i in range(len(probs))]
        diff = np.concatenate([np.abs(p - o) for p, o in zip(probs.values(), other, strict=True)])
        flips = sum(int(((p >= 0.5) != (o >= 0.5)).sum()) for p, o in zip(probs.values(), other, strict=True))
        print(f"against {args.against} ({ref['cpu_ms'].mean():.1f} CPU-ms): max |diff| {diff.max():.2e}, "
              f"99.9 % {np.quantile(diff, 0.999):.2e}, share > 1e-4 {np.mean(diff > 1e-4):.4f}, "
              f"decisions differing {flips} of {len(diff)} ({100 * (1 - flips / len(diff)):.3f} % equal)")


if __name__ == "__main__":
    main()
