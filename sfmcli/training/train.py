"""The training loop: the paper's schedule (Adam, linear warm-up, step decay, gamma switched on late), validation,
checkpoints that resume exactly, a NaN guard, and DistributedDataParallel under torchrun.

`train(TrainConfig(...))` runs (or resumes) a run in `cfg.out`: `last.pt` (full state, every few minutes and on
Ctrl-C, SIGINT or SIGTERM, e.g. from `kill` or a cluster scheduler), `best.pt` (best validation mAP@5),
`history.jsonl` (one line per validation).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import random
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sfmcli.errors import InputError, SfmcliError
from sfmcli.io import atomic_write
from sfmcli.model.config import SFMambaConfig, variant_config
from sfmcli.model.sfmambanet import SFMambaNet
from sfmcli.precision import autocast, resolve_precision
from sfmcli.pruner import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    load_model,
    read_checkpoint,
    resolve_device,
    save_checkpoint,
)
from sfmcli.side_info import item_side_features
from sfmcli.training.data import PairDataset
from sfmcli.training.losses import total_loss


@dataclass
class TrainConfig:
    """One training run. Defaults are the paper's recipe (Section III-F)."""

    train: str
    out: str
    val: str | None = None
    variant: str = "full"
    steps: int = 500_000
    batch_size: int = 32
    accumulate: int = 1  # batches per optimiser step (gradient accumulation): the step averages their gradients
    num_corr: int = 2000
    lr: float = 1e-3
    warmup: int = 10_000
    decay_every: int = 20_000
    decay_factor: float = 0.4
    geo_start: int = 20_000  # gamma = 0 before this step
    geo_weight: float = 0.5  # gamma afterwards
    val_every: int = 5_000
    val_pairs: int = 200
    checkpoint_minutes: float = 5.0
    seed: int = 0
    device: str = "auto"
    workers: int = 2
    side: str = ""  # side information per match (`sfmcli.side_info`, e.g. "ratio,angle,scale"); our extension
    use_ratio: bool = False  # the old spelling of side="ratio"
    augment: bool = True  # random image swap
    ratio_test_prob: float = 0.0  # share of pairs reduced to their matches with ratio < ratio_test
    ratio_test: float = 0.8
    rotate_deg: float = 0.0  # virtual rotation of either camera about its centre, up to this angle (PairDataset)
    crop_prob: float = 0.0  # share of pairs cut to a random sub-window of one image (PairDataset)
    model_overrides: dict = dataclasses.field(default_factory=dict)  # SFMambaConfig fields (smaller test models)
    init: str | None = None  # start from these weights (fresh optimiser and schedule), e.g. weights/full.pt
    precision: str = "auto"  # forward in fp32 or bf16 autocast (fp32 master weights); see model.precision

    def model_config(self) -> SFMambaConfig:
        return variant_config(self.variant, side_info=self.side_info(), **self.model_overrides)

    def side_info(self) -> str:
        """The side information names, the old use_ratio included."""
        return self.side or ("ratio" if self.use_ratio else "")


def learning_rate(cfg: TrainConfig, step: int) -> float:
    """Linear warm-up to cfg.lr over cfg.warmup steps, then x decay_factor every decay_every steps."""
    warm = min(1.0, (step + 1) / cfg.warmup) if cfg.warmup > 0 else 1.0
    return cfg.lr * warm * cfg.decay_factor ** (step // cfg.decay_every)


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state()[1].tolist(),
            "numpy_pos": int(np.random.get_state()[2]), "python": list(random.getstate()[1])}


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(("MT19937", np.array(state["numpy"], dtype=np.uint32), state["numpy_pos"], 0, 0.0))
    random.setstate((3, tuple(state["python"]), None))


def _batches(dataset: PairDataset, cfg: TrainConfig, start_step: int, rank: int, world: int):
    """Endless batches; epoch e visits the pairs in a permutation fixed by (seed, e), so a resumed run sees the
    same stream as an uninterrupted one."""
    per_epoch = max(1, len(dataset) // (cfg.batch_size * world))
    epoch, offset = divmod(start_step, per_epoch)
    while True:
        dataset.epoch = epoch
        order = np.random.default_rng((cfg.seed, epoch)).permutation(len(dataset))
        order = order[rank::world]
        sampler = order[offset * cfg.batch_size: per_epoch * cfg.batch_size].tolist()
        # a generator of its own: a loader otherwise draws its workers' base seed from the global RNG, one
        # draw per loader, so a run resumed mid-epoch would end with another RNG state than an uninterrupted one
        seed = int(np.random.SeedSequence([cfg.seed, epoch]).generate_state(1)[0])
        loader = torch.utils.data.DataLoader(dataset, batch_size=cfg.batch_size, sampler=sampler,
                                             num_workers=cfg.workers, drop_last=True,
                                             persistent_workers=False, generator=torch.Generator().manual_seed(seed))
        yield from loader
        epoch, offset = epoch + 1, 0


@torch.no_grad()
def validate(model: SFMambaNet, dataset: PairDataset, max_pairs: int, device: torch.device) -> dict:
    """Pose mAP@5/10/20 without RANSAC (network E, pose from the verified inliers) and P/R/F of the full-size
    verification against the labels, on the first `max_pairs` pairs (all their correspondences)."""
    from sfmcli.evaluation.metrics import inlier_counts, pose_map, precision_recall_f1
    from sfmcli.geometry import pose_error, recover_pose
    from sfmcli.model.eight_point import project_to_essential, symmetric_epipolar_distance

    was_training = model.training
    model.eval()
    errors, counts = [], []
    for i in range(min(max_pairs, len(dataset))):
        item = dataset.data[i]
        x = torch.from_numpy(item["xs"]).to(device)[None]
        data = {"x": x}
        if model.cfg.side_channels:
            side = item_side_features(model.cfg.side_info, item)
            data["side"] = torch.from_numpy(side).to(device)[None]
        out = model(data)
        E = project_to_essential(out["E"])
        verified = (symmetric_epipolar_distance(x, E) < model.cfg.verify_threshold)[0].cpu().numpy()
        counts.append(inlier_counts(verified, item["ys"] < 1e-4))
        err = 180.0
        if verified.sum() >= 5:
            R, t, _ = recover_pose(E[0].double().cpu().numpy(), item["xs"][:, :2], item["xs"][:, 2:], verified)
            err = max(pose_error(item["R"], item["t"], R, t))
        errors.append(err)
    model.train(was_training)
    p, r, f = precision_recall_f1(counts)
    m5, m10, m20 = pose_map(errors, (5, 10, 20))
    return {"map@5": 100 * m5, "map@10": 100 * m10, "map@20": 100 * m20, "precision": 100 * p,
            "recall": 100 * r, "f1": 100 * f, "median_err_deg": float(np.median(errors)), "pairs": len(errors)}


def _accumulate_gradients(ddp_model: torch.nn.Module, batches, count: int, precision: str, device: torch.device,
                          gamma: float, world: int) -> tuple[torch.Tensor, dict]:
    """Forward and backward `count` batches of `batches`, the gradients summing to those of their mean loss (DDP
    all-reduces once, on the last). Returns (mean loss, the last batch's parts); the loss is non-finite, and the
    gradients partial, when any batch's loss on any rank was not finite (every batch is still drawn, so the data
    stream does not depend on it)."""
    total, parts, finite = torch.zeros(()), {}, True
    for i in range(count):
        batch = {k: v.to(device) for k, v in next(batches).items()}
        if not finite:
            continue
        sync = i == count - 1 or world <= 1
        with contextlib.nullcontext() if sync else ddp_model.no_sync():
            try:
                with autocast(precision, device):
                    out = ddp_model({"x": batch["x"], **({"side": batch["side"]} if "side" in batch else {})})
                # the loss outside autocast, in fp32: the geometric term's residuals are O(1e-4) and the balanced
                # BCE sums thousands of terms; the weights, gradients and Adam state stay fp32
                loss, parts = total_loss(out, batch, gamma)
            except torch.linalg.LinAlgError:  # the eight-point eigensolver fails on non-finite weights
                loss, parts = torch.tensor(float("nan")), {"cls": float("nan"), "geo": float("nan")}
            finite = _all_ranks(bool(torch.isfinite(loss)), world, device)
            if finite:
                (loss / count).backward()
                total = total + loss.detach().cpu() / count
    return (total if finite else torch.tensor(float("nan"))), parts


MAX_SKIPPED_IN_A_ROW = 20  # non-finite steps in a row after which a run counts as diverged


def widen_side_channels(state: dict, old: int, new: int) -> dict:
    """Weights of a network with `old` side-information channels, for one with `new` > old: each stage's input
    embedding (D, 4 + old [+ 1 for the previous stage's weights]) gets zero columns for the added channels, so
    the widened network computes exactly what the original did until training gives the new inputs weight."""
    out = dict(state)
    for key, w in state.items():
        if key.startswith("stages.") and key.endswith(".lgc.embed.weight"):
            cut = 4 + old
            out[key] = torch.cat([w[:, :cut], w.new_zeros(w.shape[0], new - old), w[:, cut:]], 1)
    return out


def narrow_mamba(state: dict, model: torch.nn.Module) -> dict:
    """Weights of a network with a larger Mamba expansion, for `model` with a smaller one: in each direction of
    each Mamba layer, the inner channels whose out-projection columns have the largest norms are kept (with
    their in-projection rows for x and z, convolution, dt projection, A, D and x-projection columns), so the
    narrowed network starts from the channels that carried most of the output."""
    from sfmcli.model.ssm import MambaLayer

    out = dict(state)
    for name, layer in model.named_modules():
        if not isinstance(layer, MambaLayer):
            continue
        pre, d = f"{name}.", layer.d_inner
        d_src = state[f"{pre}in_proj.0.weight"].shape[0] // 2
        keep = []
        for k in range(layer.directions):
            norms = state[f"{pre}out_proj.{k}.weight"].norm(dim=0)
            idx = norms.topk(d).indices.sort().values
            keep.append(idx + k * d_src)
            out[f"{pre}in_proj.{k}.weight"] = state[f"{pre}in_proj.{k}.weight"][torch.cat([idx, idx + d_src])]
            out[f"{pre}x_proj.{k}.weight"] = state[f"{pre}x_proj.{k}.weight"][:, idx]
            out[f"{pre}dt_proj.{k}.weight"] = state[f"{pre}dt_proj.{k}.weight"][idx]
            out[f"{pre}dt_proj.{k}.bias"] = state[f"{pre}dt_proj.{k}.bias"][idx]
            out[f"{pre}out_proj.{k}.weight"] = state[f"{pre}out_proj.{k}.weight"][:, idx]
        rows = torch.cat(keep)
        for key in ("conv.weight", "conv.bias", "A_log", "D"):
            out[pre + key] = state[pre + key][rows]
    return out


def _finite_gradients(model: torch.nn.Module) -> bool:
    return all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in model.parameters())


def _all_ranks(flag: bool, world: int, device: torch.device) -> bool:
    """`flag` and the same flag of every other rank (so that all ranks skip the same steps under DDP)."""
    if world <= 1:
        return flag
    import torch.distributed as dist

    value = torch.tensor([float(flag)], device=device)
    dist.all_reduce(value, op=dist.ReduceOp.MIN)
    return bool(value.item())


def _distributed() -> tuple[int, int]:
    """(rank, world size) under torchrun, initialising the process group; (0, 1) otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), world


class _StopRequest:
    """What the stop signals set: the first one's name, acted on between two steps (a KeyboardInterrupt raised
    inside the handler could land in a garbage-collector callback, where Python swallows it, and could leave a
    half-applied step); a second signal stops at once."""

    def __init__(self) -> None:
        self.received: str | None = None

    def handler(self, signum, frame) -> None:
        if self.received is not None:
            raise KeyboardInterrupt(signal.Signals(signum).name)
        self.received = signal.Signals(signum).name


@contextlib.contextmanager
def _stop_signals():
    """SIGTERM, and SIGINT even where the shell started the run with it ignored (`nohup ... &`), request a stop
    that the loop turns into a checkpoint and KeyboardInterrupt. Yields the _StopRequest."""
    stop = _StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = {sig: signal.signal(sig, stop.handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def train(cfg: TrainConfig, resume: bool = False, progress: bool | None = True, stop_after: int | None = None) -> dict:
    """Run (or resume) training. progress: True = a rich bar, None = a plain log line every 25 steps, False =
    silent. `stop_after` ends this call after that many steps (for tests and time-boxed sessions); the run itself
    stays resumable. Returns a summary dict."""
    if cfg.accumulate < 1:
        raise InputError(f"--accumulate must be at least 1, got {cfg.accumulate}")
    rank, world = _distributed()
    device = resolve_device(cfg.device)
    precision = resolve_precision(cfg.precision, device, "train")
    if world > 1 and device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    out_dir = Path(cfg.out)
    last = out_dir / "last.pt"
    if not resume and last.exists():
        raise InputError(f"{out_dir} already holds a run (last.pt); pass --resume to continue it or choose --out")
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)
    model = SFMambaNet(cfg.model_config()).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    step, best, history = 0, -1.0, []
    if resume:
        if not last.exists():
            raise InputError(f"nothing to resume: {last} not found")
        ckpt = read_checkpoint(last)
        saved = TrainConfig(**ckpt["train_config"])
        if saved.variant != cfg.variant:
            raise InputError(f"{last} is a run of variant {saved.variant!r}; resume it with the same --variant")
        if saved.model_config().side_info != cfg.model_config().side_info:
            raise InputError(f"{last} is a run with side information {saved.side_info() or 'none'!r}; resume it "
                             f"with the same --side")
        if saved.model_config().architecture() != cfg.model_config().architecture():
            raise InputError(f"{last} is a run with another architecture (expand {saved.model_config().expand}); "
                             f"resume it with the same options")
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        step, best, history = ckpt["step"], ckpt["best"], ckpt["history"]
        _set_rng_state(ckpt["rng"])
    elif cfg.init:
        init_model, init_ckpt = load_model(cfg.init)
        state = init_model.state_dict()
        have, want = init_model.cfg.architecture(), model.cfg.architecture()
        same_but_side = {**have, "side_channels": 0} == {**want, "side_channels": 0}
        if same_but_side and have["side_channels"] < want["side_channels"]:
            state = widen_side_channels(state, have["side_channels"], want["side_channels"])
        elif {**have, "expand": 0} == {**want, "expand": 0} and have["expand"] > want["expand"]:
            state = narrow_mamba(state, model)
        elif have != want:
            raise InputError(f"--init {cfg.init} holds variant {init_ckpt.get('variant')!r} with another config "
                             f"than --variant {cfg.variant}")
        model.load_state_dict(state)
    ddp_model = model
    if world > 1:
        ddp_model = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.index
                                                              is not None else None)
    train_set = PairDataset(cfg.train, cfg.num_corr, cfg.side_info(), cfg.augment, cfg.seed, cfg.ratio_test_prob,
                            cfg.ratio_test, rotate_deg=cfg.rotate_deg, crop_prob=cfg.crop_prob)
    val_set = PairDataset(cfg.val, cfg.num_corr, cfg.side_info()) if cfg.val else None
    if len(train_set) < cfg.batch_size * world:
        raise InputError(f"{cfg.train} has {len(train_set)} pairs, fewer than one batch ({cfg.batch_size})")
    out_dir.mkdir(parents=True, exist_ok=True)
    if resume and rank == 0 and (history or (out_dir / "history.jsonl").exists()):
        # the checkpoint's history is authoritative: a kill after a validation line was appended but before the
        # next save leaves a line that the resumed run writes again
        with atomic_write(out_dir / "history.jsonl") as tmp:
            tmp.write_text("".join(json.dumps(res) + "\n" for res in history))

    def checkpoint(path: Path) -> None:
        if not all(bool(torch.isfinite(p).all()) for p in model.parameters()):
            raise SfmcliError(f"non-finite parameters at step {step}: not saved; the last good checkpoint is {last}")
        if rank == 0:
            save_checkpoint(path, model, cfg.variant, {
                "optimizer": optimizer.state_dict(), "step": step, "best": best, "history": history,
                "train_config": dataclasses.asdict(cfg), "rng": _rng_state()})

    summary = {"start_step": step, "skipped_steps": 0}
    skipped_in_a_row = 0
    end = cfg.steps if stop_after is None else min(cfg.steps, step + stop_after)
    last_save = time.monotonic()
    t_start, losses = time.perf_counter(), []
    bar = _progress(bool(progress) and rank == 0)

    def log(message: str) -> None:
        if bar:
            bar.console.print(message)
        else:
            print(message, flush=True)

    task = bar.add_task("training", total=cfg.steps, completed=step, loss=float("nan"), lr=0.0) if bar else None
    model.train()
    batches = _batches(train_set, cfg, step * cfg.accumulate, rank, world)
    with _stop_signals() as stop:
        try:
            if bar:
                bar.start()
            while step < end:
                if stop.received:
                    raise KeyboardInterrupt(stop.received)
                lr = learning_rate(cfg, step)
                for group in optimizer.param_groups:
                    group["lr"] = lr
                gamma = cfg.geo_weight if step >= cfg.geo_start else 0.0
                optimizer.zero_grad(set_to_none=True)
                loss, parts = _accumulate_gradients(ddp_model, batches, cfg.accumulate, precision, device, gamma,
                                                    world)
                # a non-finite loss or gradient skips the update (the eight-point's eigh backward gives them when
                # fewer than 8 weights are positive); many in a row mean the run diverged
                if _all_ranks(_finite_gradients(model), world, device) and torch.isfinite(loss):
                    optimizer.step()
                    skipped_in_a_row = 0
                    losses.append(float(loss.detach()))
                else:
                    summary["skipped_steps"] += 1
                    skipped_in_a_row += 1
                    if skipped_in_a_row >= MAX_SKIPPED_IN_A_ROW:
                        raise SfmcliError(f"training diverged: {skipped_in_a_row} steps in a row had a non-finite "
                                          f"loss or gradient up to step {step} (cls {parts['cls']:.4g}, geo "
                                          f"{parts['geo']:.4g}); the last good checkpoint is {last}; resume with a "
                                          f"lower --lr")
                step += 1
                if bar:
                    bar.update(task, completed=step, loss=float(np.mean(losses[-20:])), lr=lr)
                elif rank == 0 and progress is not False and step % 25 == 0:  # plain log lines without a bar
                    rate = (step - summary["start_step"]) / (time.perf_counter() - t_start)
                    log(f"step {step} loss {np.mean(losses[-25:]):.4f} lr {lr:.2e} {rate:.3f} it/s")
                if val_set is not None and rank == 0 and (step % cfg.val_every == 0 or step == cfg.steps):
                    res = validate(model, val_set, cfg.val_pairs, device)
                    res["step"] = step
                    history.append(res)
                    with open(out_dir / "history.jsonl", "a") as f:
                        f.write(json.dumps(res) + "\n")
                    if res["map@5"] > best:
                        best = res["map@5"]
                        save_checkpoint(out_dir / "best.pt", model, cfg.variant, {"step": step, "validation": res})
                    if progress is not False:
                        log(f"step {step}: val mAP@5 {res['map@5']:.2f}  P {res['precision']:.1f}  "
                            f"R {res['recall']:.1f}  F {res['f1']:.1f}  median {res['median_err_deg']:.2f} deg")
                if time.monotonic() - last_save > 60 * cfg.checkpoint_minutes:
                    checkpoint(last)
                    last_save = time.monotonic()
        except KeyboardInterrupt:
            checkpoint(last)
            raise
        finally:
            if bar:
                bar.stop()
    checkpoint(last)
    elapsed = time.perf_counter() - t_start
    done = step - summary["start_step"]
    summary.update(step=step, steps_per_s=done / elapsed if elapsed > 0 else math.nan, wall_s=elapsed,
                   final_loss=float(np.mean(losses[-20:])) if losses else math.nan, best_map5=best,
                   history=history, precision=precision)
    return summary


def export_weights(checkpoint: str | Path, out: str | Path) -> dict:
    """Write the model-only part of a training checkpoint (what `match --weights` loads) to `out`."""
    ckpt = read_checkpoint(checkpoint)
    keep = {k: ckpt[k] for k in ("step", "validation", "train_config", "history") if k in ckpt}
    payload = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "variant": ckpt["variant"],
               "config": ckpt["config"], "model": ckpt["model"], **keep}
    from sfmcli.io import atomic_write

    with atomic_write(out) as tmp:
        torch.save(payload, tmp)
    return payload


def _progress(enabled: bool):
    """A rich progress bar with loss, lr, it/s and ETA, or None."""
    if not enabled:
        return None
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        ProgressColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )
    from rich.text import Text

    class SpeedColumn(ProgressColumn):
        def render(self, task) -> Text:
            return Text(f"{task.speed:.2f} it/s" if task.speed else "-- it/s")

    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("loss {task.fields[loss]:.4f}  lr {task.fields[lr]:.2e}"), SpeedColumn(),
                    TimeElapsedColumn(), TimeRemainingColumn())
