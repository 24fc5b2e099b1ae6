"""`sfmcli train`: train an SFMambaNet variant on OANet-layout HDF5 data (YFCC100M/SUN3D dumps or rendered)."""

from __future__ import annotations

import contextlib
import json
import os

import click

from sfmcli.cli.options import DEVICE_CHOICES, output_file, output_folder, precision_option, resolve_output
from sfmcli.model.config import VARIANTS


@click.command("train")
@click.option("--train", "train_path", required=True, help="Training HDF5 file(s), comma-separated.")
@click.option("--val", "val_path", type=click.Path(dir_okay=False), help="Validation HDF5 file.")
@click.option("--output", "-o", type=click.Path(file_okay=False), callback=output_folder,
              help="Run folder (checkpoints, history).")
@click.option("--out", "out_old", type=click.Path(file_okay=False), callback=output_folder,
              deprecated="use -o/--output", help="Old spelling of -o/--output.")
@click.option("--variant", type=click.Choice(list(VARIANTS)), default="full", show_default=True,
              help="Network variant (sfmcli.model.config.VARIANTS).")
@click.option("--steps", type=int, default=500_000, show_default=True, help="Optimiser steps in all.")
@click.option("--batch-size", type=int, default=32, show_default=True, help="Pairs per step.")
@click.option("--accumulate", type=click.IntRange(min=1), default=1, show_default=True,
              help="Batches per optimiser step (gradient accumulation): a step sees --accumulate x --batch-size "
                   "pairs per process.")
@click.option("--num-corr", type=int, default=2000, show_default=True, help="Correspondences per pair (N).")
@click.option("--lr", type=float, default=1e-3, show_default=True, help="Adam learning rate after warm-up.")
@click.option("--warmup", type=int, default=10_000, show_default=True, help="Linear warm-up steps.")
@click.option("--decay-every", type=int, default=20_000, show_default=True,
              help="Steps between learning-rate decays.")
@click.option("--decay-factor", type=float, default=0.4, show_default=True,
              help="Factor of each learning-rate decay.")
@click.option("--geo-start", type=int, default=20_000, show_default=True, help="Step at which gamma switches on.")
@click.option("--geo-weight", type=float, default=0.5, show_default=True, help="gamma after --geo-start.")
@click.option("--val-every", type=int, default=5_000, show_default=True, help="Steps between validations.")
@click.option("--val-pairs", type=int, default=200, show_default=True, help="Validation pairs per validation.")
@click.option("--checkpoint-minutes", type=float, default=5.0, show_default=True,
              help="Minutes between checkpoints (OUTPUT/last.pt).")
@click.option("--side", "side", default="", show_default=True,
              help="Side information per match, comma-separated: ratio (the ratio-test value), angle (the "
                   "keypoints' orientation change), scale (their log size ratio); none by default (the paper's "
                   "coordinates only).")
@click.option("--use-ratio", is_flag=True, hidden=True, help="Old spelling of --side ratio.")
@click.option("--augment/--no-augment", default=True, show_default=True, help="The random image swap.")
@click.option("--ratio-test-prob", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Share of training pairs reduced to their matches that pass the ratio test (--ratio-test).")
@click.option("--ratio-test", type=click.FloatRange(0, 1, min_open=True), default=0.8, show_default=True,
              help="Ratio-test threshold of --ratio-test-prob.")
@click.option("--rotate-deg", type=click.FloatRange(0, 90), default=0.0, show_default=True,
              help="Turn either camera about its centre by a random rotation of up to this angle (labels "
                   "recomputed, points that leave the image dropped).")
@click.option("--crop-prob", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Share of training pairs cut to a random sub-window of one image.")
@click.option("--cluster-order", type=click.Choice(["assignment", "logits"]), default="assignment",
              show_default=True, help="SSCM's scan order (see SFMambaConfig.cluster_order).")
@click.option("--detach-weights/--attach-weights", default=True, show_default=True,
              help="Whether stage 2's input weights are detached from stage 1's graph.")
@click.option("--expand", type=click.IntRange(min=1), default=2, show_default=True,
              help="Mamba expansion (inner channels = expand x D); with --init from a larger one, each Mamba layer "
                   "keeps the inner channels with the largest out-projection norms.")
@click.option("--workers", type=int, default=2, show_default=True, help="Data loader processes.")
@click.option("--threads", type=click.IntRange(min=1), help="torch CPU threads (default: torch's choice).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of initialisation, data order and swaps.")
@click.option("--device", type=click.Choice(DEVICE_CHOICES), default="auto", show_default=True,
              help="Where to train: auto (CUDA when available), cpu or cuda.")
@precision_option
@click.option("--resume", is_flag=True, help="Continue the run in OUTPUT from its last.pt.")
@click.option("--init", "init_path", type=click.Path(dir_okay=False),
              help="Start from these weights (e.g. weights/full.pt) with a fresh optimiser and schedule; "
                   "with --use-ratio, coordinate-only weights start with zero weight on the ratio input.")
@click.option("--stop-after", type=int, help="End this invocation after this many steps (the run stays resumable).")
@click.option("--export", "export_path", type=click.Path(dir_okay=False), callback=output_file,
              help="After training, write the best (else last) weights, model only, to this path.")
@click.option("--quiet", "-q", is_flag=True, help="Plain log lines instead of a progress bar (for logs).")
def command(train_path, val_path, output, out_old, variant, steps, batch_size, accumulate, num_corr, lr, warmup,
            decay_every, decay_factor, geo_start, geo_weight, val_every, val_pairs, checkpoint_minutes, side,
            use_ratio, augment, ratio_test_prob, ratio_test, rotate_deg, crop_prob, cluster_order, detach_weights,
            expand, workers, threads, seed, device, precision, resume, init_path, stop_after, export_path, quiet):
    """Train a variant with the paper's recipe (Adam, warm-up, x0.4 decay, BCE + gamma * geometric loss).

    Checkpoints go to OUTPUT/last.pt every few minutes and on Ctrl-C; OUTPUT/best.pt keeps the best validation mAP@5.
    Under torchrun the run uses DistributedDataParallel (gloo on the CPU, nccl on CUDA).
    """
    from pathlib import Path

    import torch
    from rich.console import Console

    from sfmcli.lock import output_lock
    from sfmcli.training.train import TrainConfig, export_weights, train

    out = resolve_output(output, out_old, "--out")
    if use_ratio:
        click.echo("DeprecationWarning: --use-ratio is deprecated; use --side ratio", err=True)
        side = ",".join(filter(None, [side, "ratio"]))
    from sfmcli.side_info import parse_side_info

    side = ",".join(parse_side_info(side))
    if threads:
        torch.set_num_threads(threads)
    cfg = TrainConfig(train=train_path, val=val_path, out=out, variant=variant, steps=steps, batch_size=batch_size,
                      accumulate=accumulate,
                      num_corr=num_corr, lr=lr, warmup=warmup, decay_every=decay_every, decay_factor=decay_factor,
                      geo_start=geo_start, geo_weight=geo_weight, val_every=val_every, val_pairs=val_pairs,
                      checkpoint_minutes=checkpoint_minutes, seed=seed, device=device, workers=workers,
                      side=side, augment=augment, ratio_test_prob=ratio_test_prob,
                      ratio_test=ratio_test, rotate_deg=rotate_deg, crop_prob=crop_prob, init=init_path,
                      precision=precision,
                      model_overrides={"cluster_order": cluster_order, "detach_weights": detach_weights,
                                       "expand": expand})
    console = Console()
    # under torchrun every rank shares the run folder and rank 0 writes it: one lock per run
    lock = output_lock(out) if int(os.environ.get("RANK", "0")) == 0 else contextlib.nullcontext()
    try:
        with lock:
            summary = train(cfg, resume=resume, progress=None if quiet else True, stop_after=stop_after)
    except KeyboardInterrupt:
        console.print(f"Interrupted; state saved to {Path(out) / 'last.pt'} (continue with --resume).")
        raise SystemExit(130) from None
    console.print(f"step {summary['step']}  {summary['steps_per_s']:.3f} steps/s ({summary['precision']})  "
                  f"loss {summary['final_loss']:.4f}  "
                  f"best val mAP@5 {summary['best_map5']:.2f}")
    if export_path:
        best = Path(out) / "best.pt"
        source = best if best.exists() else Path(out) / "last.pt"
        export_weights(source, export_path)
        console.print(f"exported {source} -> {export_path}")
    from sfmcli.io import atomic_write

    with atomic_write(Path(out) / "summary.json") as tmp:
        tmp.write_text(json.dumps({k: v for k, v in summary.items() if k != "history"}, indent=2))
