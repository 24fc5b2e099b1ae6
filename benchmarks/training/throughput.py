"""Training throughput: samples per second of one training step (forward, the paper's loss, backward, Adam) of
SFMambaNet, as `sfmcli train` runs it, for several N, and where the time goes.

    python -m benchmarks.training.throughput [--num-corr 512,1000,2000] [--batch-size 4] [--threads 1]
        [--variant full] [--clusters 256] [--precision auto] [--steps 6] [--profile 25]

The correspondences are random (uniform in the normalised image, labels drawn at a 20 % inlier ratio): the
network's cost does not depend on their values, only on N, B and the config; the data loader is not timed (it runs
in its own processes with `--workers`). Each setting runs `--steps` steps after two warm-up steps; the median is
reported. `--profile K` adds the K operations with the most self time at the first N (torch.profiler).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from sfmcli.model.config import variant_config
from sfmcli.model.sfmambanet import SFMambaNet
from sfmcli.precision import autocast, resolve_precision
from sfmcli.training.losses import total_loss


def random_batch(batch: int, n: int, gen: torch.Generator) -> dict:
    """A batch shaped like the trainer's: x (B, N, 4), ys (B, N), E (B, 3, 3) unit norm, virt (B, 100, 4)."""
    inlier = torch.rand(batch, n, generator=gen) < 0.2
    e = torch.linalg.qr(torch.randn(batch, 3, 3, generator=gen))[0]
    return {"x": torch.rand(batch, n, 4, generator=gen) * 2 - 1,
            "ys": torch.where(inlier, 1e-6, 1e-2), "E": e / e.flatten(1).norm(dim=1)[:, None, None],
            "virt": torch.rand(batch, 100, 4, generator=gen) * 2 - 1}


def time_steps(model: SFMambaNet, batch: dict, steps: int, precision: str) -> list[float]:
    """Seconds of each of `steps` training steps on `batch`, after two untimed ones."""
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-5)
    times = []
    for i in range(steps + 2):
        start = time.perf_counter()
        with autocast(precision, torch.device("cpu")):
            out = model({"x": batch["x"]})
        loss, _ = total_loss(out, batch, 0.5)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if i >= 2:
            times.append(time.perf_counter() - start)
    return times


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--num-corr", default="512,1000,2000", help="Comma-separated N.")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--variant", default="full")
    parser.add_argument("--clusters", type=int, default=256, help="m, DiffPool clusters.")
    parser.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16"])
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--profile", type=int, default=0, help="Show the K costliest operations (0: none).")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    precision = resolve_precision(args.precision, torch.device("cpu"), "train")
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    model = SFMambaNet(variant_config(args.variant, num_clusters=args.clusters)).train()
    print(f"variant {args.variant}, m {args.clusters}, batch {args.batch_size}, {args.threads} thread(s), "
          f"{precision}, torch {torch.__version__}")
    print("| N | step (median) | samples/s |\n| --- | --- | --- |")
    sizes = [int(n) for n in args.num_corr.split(",")]
    for n in sizes:
        step = statistics.median(time_steps(model, random_batch(args.batch_size, n, gen), args.steps, precision))
        print(f"| {n} | {1000 * step:.0f} ms | {args.batch_size / step:.2f} |", flush=True)
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        batch = random_batch(args.batch_size, sizes[0], gen)
        with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
            time_steps(model, batch, 1, precision)
        events = sorted(prof.key_averages(group_by_input_shape=True), key=lambda e: -e.self_cpu_time_total)
        total = sum(e.self_cpu_time_total for e in events)
        print(f"\nprofile at N = {sizes[0]} (three steps, self time {total / 1000:.0f} ms):")
        for e in events[:args.profile]:
            print(f"{e.self_cpu_time_total / 1000:8.1f} ms {100 * e.self_cpu_time_total / total:5.1f} %  "
                  f"{e.key[:30]:30s} {str(e.input_shapes)[:80]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
