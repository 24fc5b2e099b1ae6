"""The nearest-neighbour search's two routes on real photos: the exact float32 search (`_nearest_fp32`) and the
bf16 candidate search with exact rescoring (`_nearest_bf16`, the default where the CPU multiplies bf16
natively). For each folder, its first --images images at `colmap`'s extraction settings (8192 largest-scale
RootSIFT), pairs (i, i+1) and (i, i+2): the share of rows with the same nearest, second-nearest and mutual
neighbours, and the medians and ranges of each route's time, the two in turns on every pair, one thread.

    python -m benchmarks.experiments.nn_search ../shared/data/fountain-P11/images ../shared/data/train_photos/fox
"""

from __future__ import annotations

import argparse
import os
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+")
    parser.add_argument("--images", type=int, default=6)
    parser.add_argument("--max-keypoints", type=int, default=8192)
    args = parser.parse_args()
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    import numpy as np
    import torch

    from sfmcli import matching
    from sfmcli.batch import collect_images
    from sfmcli.features import COLMAP_CONTRAST, extract_sift, load_image

    torch.set_num_threads(1)
    kernels = matching._bf16_kernels()
    if kernels is None:
        raise SystemExit("the bf16 route does not run on this CPU (no native bf16 products) or without numba")
    rows, same = 0, np.zeros(3)
    seconds: dict[str, list[float]] = {"fp32": [], "bf16": []}
    for folder in args.folders:
        first_pair = len(seconds["fp32"])
        feats = [extract_sift(load_image(p).image, max_keypoints=args.max_keypoints, rootsift=True,
                              contrast=COLMAP_CONTRAST, keep="scale")
                 for p in [e.path for e in collect_images([folder])[0]][:args.images]]
        for i in range(len(feats)):
            for j in (i + 1, i + 2):
                if j >= len(feats):
                    continue
                a, b = feats[i].descriptors, feats[j].descriptors
                if not matching._bf16_exact(a, b):
                    raise SystemExit(f"{folder}: descriptors outside the bf16 route's bound")
                out = {}
                for route in ("fp32", "bf16"):
                    start = time.perf_counter()
                    out[route] = (matching._nearest_fp32(a, b) if route == "fp32"
                                  else matching._nearest_bf16(a, b, kernels))
                    seconds[route].append(time.perf_counter() - start)
                (f0, s0, c0), (f1, s1, c1) = out["fp32"], out["bf16"]
                idx = np.arange(len(a))
                same += [(f0 == f1).sum(), (s0 == s1).sum(), ((c0[f0] == idx) == (c1[f1] == idx)).sum()]
                rows += len(a)
        here = {route: np.median(s[max(first_pair, 1):]) * 1e3 for route, s in seconds.items()}
        print(f"{folder}: {len(feats)} images, {min(len(f) for f in feats)}-{max(len(f) for f in feats)} keypoints; "
              f"median fp32 {here['fp32']:.1f} ms, bf16 {here['bf16']:.1f} ms", flush=True)
    share = same / rows * 100
    print(f"{len(seconds['fp32'])} pairs, {rows} rows: same nearest {share[0]:.4f} %, second nearest "
          f"{share[1]:.4f} %, mutual flag {share[2]:.4f} %")
    for route, s in seconds.items():
        ms = np.asarray(s[1:]) * 1e3  # the first pair of a process loads the kernels
        print(f"{route}: median {np.median(ms):.1f} ms ({ms.min():.0f}-{ms.max():.0f})")
    print(f"speed-up {np.median(seconds['fp32'][1:]) / np.median(seconds['bf16'][1:]):.2f}x")


if __name__ == "__main__":
    main()
