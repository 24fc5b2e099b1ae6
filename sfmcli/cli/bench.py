"""`sfmcli bench`: parameters, FLOPs and timings of the SFMambaNet variants (the paper's efficiency table)."""

from __future__ import annotations

import json

import click

from sfmcli.cli.options import DEVICE_CHOICES, precision_option
from sfmcli.model.config import VARIANTS


def _int_list(ctx, param, value: str | None) -> list[int]:
    if not value:
        return []
    try:
        out = [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise click.BadParameter(f"expected comma-separated integers, got {value!r}") from None
    if any(v < 2 for v in out):
        raise click.BadParameter("every N must be at least 2")
    return out


def _variants(ctx, param, value: str) -> list[str]:
    names = [v.strip() for v in value.split(",") if v.strip()]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown or not names:
        raise click.BadParameter(f"unknown variant(s) {', '.join(unknown) or '(none)'}; "
                                 f"choose from {', '.join(VARIANTS)}")
    return names


@click.command("bench")
@click.option("--variants", default="full,baseline", show_default=True, callback=_variants,
              help="Comma-separated variants.")
@click.option("--n", "n", type=click.IntRange(min=2), default=2000, show_default=True, help="Correspondences.")
@click.option("--repeats", type=click.IntRange(min=1), default=10, show_default=True,
              help="Timed forwards per variant (the median is reported).")
@click.option("--curve", callback=_int_list, help="Also time these N (e.g. 500,1000,2000,4000,8000).")
@click.option("--train-batch", type=click.IntRange(min=0), default=0, show_default=True,
              help="Also time a training step (forward + backward) at this batch size.")
@click.option("--device", type=click.Choice(DEVICE_CHOICES), default="auto", show_default=True,
              help="Where to run: auto (CUDA when available), cpu or cuda.")
@precision_option
@click.option("--threads", type=click.IntRange(min=1), help="torch CPU threads.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Write the figures as JSON.")
@click.option("--plot", "plot_path", type=click.Path(dir_okay=False), help="PNG of forward time against N.")
def command(variants, n, repeats, curve, train_batch, device, precision, threads, json_path, plot_path):
    """Measure params, GFLOPs and median batch-1 forward time at N (fp32, and bf16 where the device runs it
    natively) for each variant; --precision applies to --curve."""
    from rich.console import Console
    from rich.table import Table

    from sfmcli.bench import BenchConfig, plot_curve, run_bench
    from sfmcli.io import atomic_write

    console = Console()
    cfg = BenchConfig(variants=variants, n=n, repeats=repeats, curve=curve, train_batch=train_batch, device=device,
                      precision=precision, threads=threads)
    with console.status("benchmarking") as status:
        result = run_bench(cfg, progress=lambda text: status.update(text))
    table = Table(title=f"SFMambaNet at N={n} ({result['device']}, {result['threads']} threads)")
    for col in ("variant", "params (M)", "GFLOPs", "scan GFLOPs", "forward fp32 (ms)", "forward bf16 (ms)"):
        table.add_column(col, justify="right")
    if train_batch:
        table.add_column(f"train step b={train_batch} fp32 / bf16 (ms)", justify="right")
    for name, v in result["variants"].items():
        bf16 = v["forward_ms_by_precision"]["bf16"]
        row = [name, f"{v['params_m']:.2f}", f"{v['gflops']:.2f}", f"{v['scan_gflops']:.2f}", f"{v['forward_ms']:.1f}",
               "n/a" if bf16 is None else f"{bf16:.1f}"]
        if train_batch:
            step_bf16 = v["train_step_ms_by_precision"]["bf16"]
            row.append(f"{v['train_step_ms']:.0f} / " + ("n/a" if step_bf16 is None else f"{step_bf16:.0f}"))
        table.add_row(*row)
    console.print(table)
    if "full_over_baseline" in result:
        console.print(f"full / baseline forward time: {result['full_over_baseline']:.2f}x (at least "
                      f"{result['full_over_baseline_bound']:.2f}x here: full's extra GFLOPs at this machine's fp32 "
                      f"matmul rate, {result['machine']['matmul_gflops_s']:.0f} GFLOP/s)")
    if curve:
        for name, v in result["variants"].items():
            console.print(f"{name}: " + ", ".join(f"N={k}: {t:.0f} ms" for k, t in v["curve"].items()))
    if json_path:
        with atomic_write(json_path) as tmp:
            tmp.write_text(json.dumps(result, indent=2))
    if plot_path:
        plot_curve(result, plot_path)
