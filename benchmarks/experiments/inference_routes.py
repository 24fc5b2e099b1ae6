"""Inference routes of the shipped pruner: the eager forward (the default) against `torch.compile` (inductor's C++
for the CPU, with the numba scan and k-NN selection registered as `torch.library` custom operators so that the
graph compiles around them, dynamic N). Prints the first call's time (the compilation; inductor caches its code
on disk, so a second process shows what a cold run with a warm cache pays), then per N the first call (a
recompilation where N is new) and the median CPU ms of --repeats forwards, and the largest probability
difference against eager.

    python -m benchmarks.experiments.inference_routes --n 2000,700,1500 --threads 1

Random correspondences (the forward's cost does not depend on their values); CPU time, which other jobs on the
machine inflate less than wall time.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from sfmcli.model import kernels, lgc, ssm
from sfmcli.pruner import Pruner


def register_custom_ops() -> None:
    """Route the scan and the k-NN selection through opaque custom operators (their numba bodies unchanged)."""
    scan_impl, knn_impl = kernels.selective_scan_numba, kernels.knn_smallest

    @torch.library.custom_op("sfmcli_bench::scan", mutates_args=())
    def scan(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor,
             D: torch.Tensor) -> torch.Tensor:
        return scan_impl(u, delta, A, B, C, D)

    @scan.register_fake
    def _(u, delta, A, B, C, D):
        return u.new_empty(u.shape)

    @torch.library.custom_op("sfmcli_bench::knn", mutates_args=())
    def knn(dist: torch.Tensor, k: int) -> torch.Tensor:
        return knn_impl(dist, k)

    @knn.register_fake
    def _(dist, k):
        return dist.new_empty((*dist.shape[:2], k), dtype=torch.int64)

    ssm.selective_scan = lambda *t: scan(*(x.contiguous() for x in t))
    lgc.kernels.knn_smallest = knn


def time_route(forward, sizes: list[int], repeats: int, reference: dict | None) -> dict:
    """{N: (first call s, median CPU ms, prob)} of `forward` on seeded random inputs."""
    out = {}
    with torch.no_grad():
        for n in sizes:
            g = np.random.default_rng(n)
            x = torch.from_numpy(((g.random((n, 4)) - 0.5) * 0.8).astype(np.float32))[None]
            start = time.perf_counter()
            prob = forward({"x": x})["prob"]
            first = time.perf_counter() - start
            cpu = []
            for _ in range(repeats):
                start = time.process_time()
                forward({"x": x})
                cpu.append((time.process_time() - start) * 1e3)
            diff = None if reference is None else float((prob - reference[n][2]).abs().max())
            out[n] = (first, statistics.median(cpu), prob, diff)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", default="2000,700,1500", help="Comma-separated N, in this order.")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    sizes = [int(v) for v in args.n.split(",")]
    model = Pruner(device="cpu", precision="fp32").model
    eager = time_route(model, sizes, args.repeats, None)
    register_custom_ops()
    compiled_times = time_route(torch.compile(model, dynamic=True), sizes, args.repeats, eager)
    print(f"torch.compile: first call (the compilation) {compiled_times[sizes[0]][0]:.1f} s")
    for n in sizes:
        e, c = eager[n], compiled_times[n]
        print(f"N={n}: eager {e[1]:.1f} CPU-ms; compiled {c[1]:.1f} CPU-ms ({c[1] / e[1]:.2f}x), first call "
              f"{c[0]:.1f} s, max |prob - eager| {c[3]:.1e}")


if __name__ == "__main__":
    main()
