"""Inference with SFMambaNet: load a checkpoint safely and prune N x 4 normalised correspondences.

`Pruner(weights, device, precision).predict(x (N, 4)) -> PrunerOutput`: inlier probabilities for all N, the
network's own model (E from the weighted eight-point algorithm, or H from the weighted DLT) and the full-size
verification of all N correspondences against it.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from sfmcli.errors import InputError, WeightsError
from sfmcli.model.config import SFMambaConfig
from sfmcli.model.eight_point import (
    project_to_essential,
    symmetric_epipolar_distance,
    symmetric_transfer_error,
    weighted_dlt_homography,
)
from sfmcli.model.sfmambanet import SFMambaNet
from sfmcli.precision import autocast, resolve_precision

CHECKPOINT_FORMAT = "sfmcli-sfmambanet"
CHECKPOINT_VERSION = 1
DEFAULT_VARIANT = "full"


def weights_dirs() -> list[Path]:
    """Where shipped weights are looked for: $SFMCLI_WEIGHTS, the source tree's weights/, the install prefix."""
    dirs = [Path(os.environ["SFMCLI_WEIGHTS"])] if os.environ.get("SFMCLI_WEIGHTS") else []
    dirs.append(Path(__file__).resolve().parent.parent / "weights")
    dirs.append(Path(sys.prefix) / "share" / "sfmcli" / "weights")
    return dirs


def default_weights(variant: str = DEFAULT_VARIANT) -> Path:
    """Path of the shipped checkpoint of `variant` (weights/<variant>.pt); WeightsError if none is installed."""
    for d in weights_dirs():
        if (d / f"{variant}.pt").is_file():
            return d / f"{variant}.pt"
    raise WeightsError(f"no shipped weights for variant {variant!r} (looked for {variant}.pt in "
                       + ", ".join(str(d) for d in weights_dirs()) + "); pass --weights PATH")


def resolve_device(device: str = "auto") -> torch.device:
    """'auto' -> CUDA when available, else CPU; 'cuda' without CUDA is a user error."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device cuda requested but CUDA is not available (use --device cpu or auto)")
    if device != "cpu" and not device.startswith("cuda"):
        raise InputError(f"unknown device {device!r}; use auto, cpu or cuda")
    return torch.device(device)


def save_checkpoint(path: str | Path, model: SFMambaNet, variant: str, extra: dict | None = None) -> None:
    """Write a checkpoint that `load_model` accepts (atomically)."""
    from sfmcli.io import atomic_write

    payload = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "variant": variant,
               "config": model.cfg.to_dict(), "model": model.state_dict(), **(extra or {})}
    with atomic_write(path) as tmp:
        torch.save(payload, tmp)


def read_checkpoint(path: str | Path) -> dict:
    """Load a checkpoint dict with weights_only safety; WeightsError for missing, corrupt or foreign files."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"weights file not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many types for corrupt files
        raise WeightsError(f"cannot read weights {path}: not a valid checkpoint ({type(exc).__name__})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise WeightsError(f"{path} is not an sfmcli SFMambaNet checkpoint")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise WeightsError(f"{path} has checkpoint version {ckpt.get('version')}, this sfmcli reads "
                           f"version {CHECKPOINT_VERSION}")
    return ckpt


def load_model(path: str | Path, expected_variant: str | None = None) -> tuple[SFMambaNet, dict]:
    """Build the network a checkpoint describes and load its weights. Returns (model in eval mode, checkpoint)."""
    ckpt = read_checkpoint(path)
    try:
        model = SFMambaNet(SFMambaConfig.from_dict(ckpt["config"]))
    except (InputError, TypeError, KeyError, ValueError, RuntimeError) as exc:  # e.g. a dimension of 0 or "x"
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise WeightsError(f"{path}: incompatible model config ({first})") from None
    if expected_variant is not None and ckpt.get("variant") != expected_variant:
        raise WeightsError(f"{path} holds weights of variant {ckpt.get('variant')!r}, expected {expected_variant!r}")
    try:
        model.load_state_dict(ckpt["model"])
    except (RuntimeError, KeyError) as exc:
        first = str(exc).strip().splitlines()[0]
        raise WeightsError(f"{path}: weights do not match their config ({first})") from None
    return model.eval(), ckpt


@dataclass
class PrunerOutput:
    """What the pruner says about N correspondences."""

    prob: np.ndarray  # (N,) float32 inlier probability
    model: np.ndarray | None  # (3, 3) E (essential) or H (homography) in normalised coordinates
    verified: np.ndarray  # (N,) bool, full-size verification against `model`
    kept: np.ndarray  # (N,) bool, the final stage's kept set that `model` was estimated from
    residual: np.ndarray  # (N,) float32, squared epipolar distance or transfer error under `model`
    timings_ms: dict = field(default_factory=dict)


class Pruner:
    """SFMambaNet with loaded weights, ready for single-pair inference. `precision`: 'auto', 'fp32' or 'bf16'
    (see sfmcli.model.precision); `self.precision` is the resolved one."""

    def __init__(self, weights: str | Path | None = None, device: str = "auto", precision: str = "auto"):
        self.device = resolve_device(device)
        self.precision = resolve_precision(precision, self.device)
        self.weights = Path(weights) if weights is not None else default_weights()
        self.model, ckpt = load_model(self.weights)
        self.model.to(self.device)
        self.variant = ckpt.get("variant", "?")
        self.cfg = self.model.cfg

    @torch.no_grad()
    def predict(self, x: np.ndarray, geometry: str = "essential", side: np.ndarray | None = None,
                verify_threshold: float | None = None) -> PrunerOutput:
        """x (N, 4) normalised [u0, v0, u1, v1]; geometry 'essential' (also used for 'fundamental') or
        'homography'; side (N, side_channels) when the weights use side information."""
        t0 = time.perf_counter()
        n = len(x)
        if self.cfg.side_channels and (side is None or side.shape != (n, self.cfg.side_channels)):
            raise InputError(f"these weights need {self.cfg.side_channels} side-information channel(s) per match")
        if n < 8:
            empty = np.zeros(n, bool)
            return PrunerOutput(np.zeros(n, np.float32), None, empty, empty, np.full(n, np.inf, np.float32))
        xt = torch.as_tensor(np.asarray(x, np.float32), device=self.device)[None]
        data = {"x": xt}
        if self.cfg.side_channels:
            data["side"] = torch.as_tensor(np.asarray(side, np.float32), device=self.device)[None]
        with autocast(self.precision, self.device):
            out = self.model(data)
        t1 = time.perf_counter()
        kept_idx = out["indices"][-1]
        kept_x = torch.gather(xt, 1, kept_idx[..., None].expand(-1, -1, 4))
        if geometry == "homography":
            model = weighted_dlt_homography(kept_x, out["weights"])
            residual = symmetric_transfer_error(xt, model)
        else:
            model = project_to_essential(out["E"])
            residual = symmetric_epipolar_distance(xt, model)
        thr = self.cfg.verify_threshold if verify_threshold is None else verify_threshold
        kept = np.zeros(n, bool)
        kept[kept_idx[0].cpu().numpy()] = True
        residual_np = residual[0].float().cpu().numpy()
        model_np = model[0].double().cpu().numpy()
        ok = bool(np.isfinite(model_np).all())
        t2 = time.perf_counter()
        return PrunerOutput(prob=out["prob"][0].float().cpu().numpy(), model=model_np if ok else None,
                            verified=(residual_np < thr) if ok else np.zeros(n, bool), kept=kept,
                            residual=residual_np,
                            timings_ms={"network": (t1 - t0) * 1e3, "verification": (t2 - t1) * 1e3})
