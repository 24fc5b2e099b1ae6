"""Efficiency of the SFMambaNet variants: parameters, FLOPs, inference and training-step time, cost against N.

`run_bench(BenchConfig(...)) -> dict` with the layout
    {"n": N, "threads": T, "device": ..., "precision": P, "variants": {name: {"params_m", "gflops", "forward_ms",
     "forward_ms_all", "forward_ms_by_precision": {"fp32": ms, "bf16": ms}, "forward_ms_all_by_precision",
     "train_step_ms", "train_step_ms_by_precision", "curve": {N_i: forward_ms}}}, "machine": {..., "bf16_native",
     "matmul_gflops_s"}, "full_over_baseline", "full_over_baseline_bound"}
"forward_ms" and "train_step_ms" are fp32; both are also timed in bf16 autocast where the device runs bf16
natively (else "bf16" is null), alternating fp32 and bf16 repeats so that both see the same machine load. The
curve is timed at the resolved `precision` P. Inputs are random correspondences (the network's cost
does not depend on their values). FLOPs come from torch.utils.flop_counter (matrix products and convolutions;
the selective scan's element-wise work is not a FLOP there and is reported separately as "scan_gflops").

"matmul_gflops_s" is this machine's fp32 rate on the model's most common product, (N k, D) x (D, D) at N = 2000,
k = 18, D = 128; "full_over_baseline_bound" = (baseline ms + extra GFLOPs of full / that rate) / baseline ms is
the lowest full / baseline time ratio reachable here in fp32 even if everything full adds ran at that rate with
no other cost (the baseline's layers are a subset of full's, at the same sizes).
"""

from __future__ import annotations

import platform
import statistics
import time
from dataclasses import dataclass, field

import torch

from sfmcli.model.config import variant_config
from sfmcli.model.sfmambanet import SFMambaNet, keep_count
from sfmcli.precision import autocast, bf16_supported, resolve_precision
from sfmcli.pruner import resolve_device


@dataclass
class BenchConfig:
    variants: list[str] = field(default_factory=lambda: ["full", "baseline"])
    n: int = 2000
    repeats: int = 10
    warmup: int = 2
    curve: list[int] = field(default_factory=list)  # extra N values for the cost curve
    train_batch: int = 0  # > 0: also time one training step (forward + backward) at this batch size and N
    device: str = "cpu"
    precision: str = "auto"  # of the curve
    threads: int | None = None
    seed: int = 0


def _inputs(batch: int, n: int, device: torch.device, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return ((torch.rand(batch, n, 4, generator=g) - 0.5) * 0.8).to(device)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def time_forward(model: SFMambaNet, x: torch.Tensor, repeats: int, warmup: int,
                 precisions: tuple[str, ...] = ("fp32",)) -> dict[str, list[float]]:
    """Wall times (ms) of `repeats` forwards of x (B, N, 4) at each of `precisions` after `warmup` untimed ones;
    the precisions take turns within every repeat."""
    times = {p: [] for p in precisions}
    with torch.no_grad():
        for i in range(warmup + repeats):
            for p in precisions:
                _sync(x.device)
                t0 = time.perf_counter()
                with autocast(p, x.device):
                    model({"x": x})
                _sync(x.device)
                if i >= warmup:
                    times[p].append((time.perf_counter() - t0) * 1e3)
    return times


def count_flops(model: SFMambaNet, x: torch.Tensor) -> float:
    """GFLOPs of one forward counted by torch.utils.flop_counter."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model({"x": x})
    return counter.get_total_flops() / 1e9


def scan_gflops(model: SFMambaNet, n: int) -> float:
    """Element-wise operations of the selective scans in one forward at N (about 6 per state element per step:
    decay exp and product, input product and sum, read-out product and sum), in GFLOPs."""
    from sfmcli.model.ssm import MambaLayer

    cfg = model.cfg
    total, length = 0.0, n
    for stage in model.stages:
        per_len = {}
        if stage.lsga is not None:
            per_len[length] = [stage.lsga.sscm.bimamba.mamba]
            per_len.setdefault(cfg.num_clusters, []).append(stage.lsga.sscm.bicsm.bimamba.mamba)
        layers = []
        for block in (stage.sigm, stage.mamba):
            if block is not None:
                layers += [m for m in block.modules() if isinstance(m, MambaLayer)]
        per_len.setdefault(length, []).extend(layers)
        for seq_len, mods in per_len.items():
            for m in mods:
                total += 6.0 * seq_len * m.directions * m.d_inner * m.d_state
        length = keep_count(length, cfg.prune_ratio)
    return total / 1e9


def matmul_rate(device: torch.device, repeats: int = 20) -> float:
    """GFLOP/s of a (36000, 128) x (128, 128) fp32 product (the k-NN edge layers' shape at N = 2000)."""
    a = torch.randn(36000, 128, device=device)
    w = torch.randn(128, 128, device=device)
    times = []
    with torch.no_grad():
        for i in range(repeats + 3):
            _sync(device)
            t0 = time.perf_counter()
            a @ w
            _sync(device)
            if i >= 3:
                times.append(time.perf_counter() - t0)
    return 2 * a.shape[0] * 128 * 128 / statistics.median(times) / 1e9


def time_train_step(model: SFMambaNet, batch: int, n: int, device: torch.device, repeats: int = 3,
                    precisions: tuple[str, ...] = ("fp32",)) -> dict[str, float]:
    """Median ms of a forward (at each of `precisions`, in turns) + backward of the classification loss at
    (batch, n) in training mode."""
    import torch.nn.functional as F

    model.train()
    x = _inputs(batch, n, device, 1)
    labels = torch.rand(batch, n, device=device) < 0.3
    times = {p: [] for p in precisions}
    for i in range(repeats + 1):
        for p in precisions:
            _sync(device)
            t0 = time.perf_counter()
            with autocast(p, device):
                out = model({"x": x})
            loss = F.binary_cross_entropy_with_logits(out["logits"][0], labels.float()) + out["E"].square().sum()
            loss.backward()
            model.zero_grad(set_to_none=True)
            _sync(device)
            if i:
                times[p].append((time.perf_counter() - t0) * 1e3)
    model.eval()
    return {p: statistics.median(t) for p, t in times.items()}


def run_bench(cfg: BenchConfig, progress=None) -> dict:
    """Measure every variant of `cfg`; `progress(text)` is called before each measurement."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = resolve_device(cfg.device)
    precision = resolve_precision(cfg.precision, device)
    native_bf16 = bf16_supported(device)
    precisions = ("fp32", "bf16") if native_bf16 else ("fp32",)
    torch.manual_seed(cfg.seed)
    result = {"n": cfg.n, "threads": torch.get_num_threads(), "device": str(device), "repeats": cfg.repeats,
              "precision": precision,
              "machine": {"cpu": platform.processor() or platform.machine(), "torch": torch.__version__,
                          "cuda": torch.cuda.get_device_name(0) if device.type == "cuda" else None,
                          "bf16_native": native_bf16, "matmul_gflops_s": matmul_rate(device)},
              "variants": {}}
    for name in cfg.variants:
        model = SFMambaNet(variant_config(name)).to(device).eval()
        x = _inputs(1, cfg.n, device, cfg.seed)
        if progress:
            progress(f"{name}: N={cfg.n} forward x{cfg.repeats} ({', '.join(precisions)})")
        times = time_forward(model, x, cfg.repeats, cfg.warmup, precisions)
        by_precision = {p: statistics.median(times[p]) if p in times else None for p in ("fp32", "bf16")}
        entry = {"params_m": sum(p.numel() for p in model.parameters()) / 1e6,
                 "gflops": count_flops(model, x), "scan_gflops": scan_gflops(model, cfg.n),
                 "forward_ms": by_precision["fp32"], "forward_ms_all": times["fp32"],
                 "forward_ms_by_precision": by_precision, "forward_ms_all_by_precision": times}
        if cfg.curve:
            entry["curve"] = {}
            for n in cfg.curve:
                if progress:
                    progress(f"{name}: N={n}")
                entry["curve"][str(n)] = statistics.median(time_forward(
                    model, _inputs(1, n, device, cfg.seed), max(3, cfg.repeats // 3), 1, (precision,))[precision])
        if cfg.train_batch:
            if progress:
                progress(f"{name}: training step, batch {cfg.train_batch}, N={cfg.n}")
            steps = time_train_step(model, cfg.train_batch, cfg.n, device, precisions=precisions)
            entry["train_step_ms"] = steps["fp32"]
            entry["train_step_ms_by_precision"] = {p: steps.get(p) for p in ("fp32", "bf16")}
        result["variants"][name] = entry
    names = list(result["variants"])
    if "full" in names and "baseline" in names:
        full, base = result["variants"]["full"], result["variants"]["baseline"]
        result["full_over_baseline"] = full["forward_ms"] / base["forward_ms"]
        extra_ms = (full["gflops"] - base["gflops"]) / result["machine"]["matmul_gflops_s"] * 1e3
        result["full_over_baseline_bound"] = (base["forward_ms"] + extra_ms) / base["forward_ms"]
    return result


def plot_curve(result: dict, path) -> None:
    """Forward time against N for every variant with a curve (log-log), written atomically to `path`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sfmcli.io import atomic_write

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, v in result["variants"].items():
        if v.get("curve"):
            ns = sorted(int(k) for k in v["curve"])
            ax.plot(ns, [v["curve"][str(k)] for k in ns], marker="o", label=name)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("correspondences N")
    ax.set_ylabel("forward time (ms)")
    ax.set_title(f"SFMambaNet inference, {result['device']}, {result['threads']} threads")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    with atomic_write(path) as tmp:
        fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png")
    plt.close(fig)
