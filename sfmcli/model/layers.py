"""Small building blocks shared by the SFMambaNet blocks. All tensors are channels-last: (B, N, D)."""

from __future__ import annotations

import functools
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn


def batch_norm_last(bn: nn.BatchNorm1d, x: torch.Tensor) -> torch.Tensor:
    """Apply a BatchNorm1d over the last axis of x (..., D) without transposing."""
    return bn(x.reshape(-1, x.shape[-1])).view(x.shape)


def context_norm(x: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """Context normalisation (Yi et al. 2018): normalise each channel over the N correspondences. x (B, N, D)."""
    centred = x - x.mean(1, keepdim=True)
    # two-pass variance by hand: Tensor.var over a strided axis is 5x slower on the CPU
    return centred * torch.rsqrt(centred.square().mean(1, keepdim=True) + eps)


def softmax(x: torch.Tensor, dim: int) -> torch.Tensor:
    """torch.softmax with the probabilities below float32's smallest normal number set to zero, as a CPU in
    flush-to-zero mode would: denormal attention weights make the matrix products that read them up to 40x
    slower on the CPU (the interaction attention took 42 ms of a 230 ms forward)."""
    p = torch.softmax(x, dim)
    return p.masked_fill(p < torch.finfo(torch.float32).tiny, 0.0)


def gather_neighbors(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, N, C), idx (B, N, k) indices into N -> (B, N, k, C)."""
    batch, n, c = x.shape
    offset = torch.arange(batch, device=x.device).view(batch, 1, 1) * n
    # index_select, not advanced indexing: 3x faster on the CPU
    return torch.index_select(x.reshape(batch * n, c), 0, (idx + offset).reshape(-1)).view(*idx.shape, c)


def gather_points(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, N, ...) and idx (B, n) -> (B, n, ...): the selected correspondences of each batch entry."""
    index = idx.view(*idx.shape, *([1] * (x.dim() - 2))).expand(*idx.shape, *x.shape[2:])
    return torch.gather(x, 1, index)


class PointCN(nn.Module):
    """ResNet block of correspondence networks (OANet/CLNet): two (Linear, ContextNorm, BatchNorm, ReLU) layers
    with a residual. (B, N, D) -> (B, N, D)."""

    def __init__(self, dim: int):
        super().__init__()
        self.lin1, self.lin2 = nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.bn1, self.bn2 = nn.BatchNorm1d(dim), nn.BatchNorm1d(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(batch_norm_last(self.bn1, context_norm(self.lin1(x))))
        y = torch.relu(batch_norm_last(self.bn2, context_norm(self.lin2(y))))
        return x + y


class MLP(nn.Module):
    """Two-layer perceptron over the channel axis: Linear, ReLU, Linear."""

    def __init__(self, dim_in: int, dim_hidden: int, dim_out: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim_in, dim_hidden), nn.ReLU(inplace=True), nn.Linear(dim_hidden, dim_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def _fp32(value):
    if isinstance(value, torch.Tensor) and value.dtype in (torch.bfloat16, torch.float16):
        return value.float()
    return value


def matmul_dtype(t: torch.Tensor) -> torch.dtype:
    """The dtype matrix products of t run in: autocast's where it is on for t's device, else t's own."""
    device = t.device.type
    return torch.get_autocast_dtype(device) if torch.is_autocast_enabled(device) else t.dtype


def full_precision(fn: Callable) -> Callable:
    """Decorator: run `fn` with autocast off and its bf16 / fp16 tensor arguments cast to float32 (the parts of
    the network that stay float32 under `sfmcli.precision.autocast`; each use says why)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        tensor = next((a for a in args if isinstance(a, torch.Tensor)), None)
        if tensor is None or not torch.is_autocast_enabled(tensor.device.type):
            return fn(*args, **kwargs)
        with torch.autocast(tensor.device.type, enabled=False):
            return fn(*(_fp32(a) for a in args), **{k: _fp32(v) for k, v in kwargs.items()})

    return wrapper


class Float32Linear(nn.Linear):
    """nn.Linear computed in float32 even under bf16 autocast (same parameters and state dict). A single output is
    a product and a sum over the channels, whose rounding does not depend on the thread count (the BLAS
    matrix-vector product's does)."""

    @full_precision
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.out_features != 1:
            return super().forward(x)
        y = (x * self.weight[0]).sum(-1, keepdim=True)
        return y if self.bias is None else y + self.bias


REDUCE_CHUNK = 256  # points per partial product of `sum_over_points`


def sum_over_points(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a^T b summed over the points: a (B, N, P), b (B, N, Q) -> (B, P, Q). One product per REDUCE_CHUNK points and
    a sum of those in a fixed order, so that the rounding does not depend on the thread count (one product over all
    N lets BLAS split N among the threads, and the rounding follows the split)."""
    batch, n, p = a.shape
    chunks = -(-n // REDUCE_CHUNK)
    pad = chunks * REDUCE_CHUNK - n
    if pad:
        a, b = F.pad(a, (0, 0, 0, pad)), F.pad(b, (0, 0, 0, pad))
    parts = torch.bmm(a.reshape(batch * chunks, REDUCE_CHUNK, p).transpose(1, 2),
                      b.reshape(batch * chunks, REDUCE_CHUNK, b.shape[-1]))
    return parts.view(batch, chunks, p, -1).sum(1)
