"""Selective state-space scan (Mamba, Gu & Dao 2023) and the Mamba layers built on it.

The scan computes, per channel d and state s,
    h_t = exp(delta_t[d] A[d, s]) h_{t-1} + delta_t[d] B_t[s] u_t[d],   y_t[d] = sum_s C_t[s] h_t[d, s] + D[d] u_t[d]
for u, delta (B, L, d_inner), A (d_inner, S), B, C (B, L, S), D (d_inner,).

Backends: mamba-ssm's fused CUDA kernel when the inputs are on CUDA and the package is installed; on the CPU
the compiled numba kernels of `kernels` for float32; otherwise an exact chunked PyTorch scan (O(sqrt(L))
Python steps over small tensors, never materialising the (B, L, d_inner, S) state tensor). SFMCLI_SCAN=torch
forces the PyTorch scan (for comparisons). `selective_scan_reference` is the naive sequential loop used in tests.
"""

from __future__ import annotations

import math
import os

import torch
import torch.nn.functional as F
from torch import nn

from sfmcli.model import kernels

try:  # optional fused kernels (CUDA only)
    from mamba_ssm.ops.selective_scan_interface import selective_scan_fn as _cuda_scan
except Exception:  # noqa: BLE001 - any import failure means "not available"
    _cuda_scan = None


def selective_scan_reference(u, delta, A, B, C, D):
    """Naive sequential scan, the definition above. Shapes as in the module docstring; returns (B, L, d_inner)."""
    batch, length, d_inner = u.shape
    h = u.new_zeros(batch, d_inner, A.shape[1])
    ys = []
    for t in range(length):
        h = torch.exp(delta[:, t, :, None] * A) * h + (delta[:, t] * u[:, t])[:, :, None] * B[:, t, None, :]
        ys.append((h * C[:, t, None, :]).sum(-1))
    return torch.stack(ys, 1) + u * D


def selective_scan_chunked(u, delta, A, B, C, D, chunk: int | None = None):
    """Exact chunked scan: split L into chunks scanned in parallel, then carry states across chunk borders.

    Pass 1 scans every chunk from a zero state, pass 2 propagates the true entering state of each chunk with the
    chunk's total decay exp(A * sum(delta)), pass 3 rescans the chunks from those states and reads out y.
    Shapes as in the module docstring, except that A may also be (B, d_inner, S) and D (B, d_inner) to give each
    batch entry its own parameters (used to run both directions of a bidirectional layer in one scan).
    Returns (B, L, d_inner).
    """
    batch, length, d_inner = u.shape
    state = A.shape[-1]
    A4 = A.reshape(-1, 1, d_inner, state)  # (B or 1, 1, d_inner, S), broadcast over chunks
    D3 = D.reshape(-1, 1, d_inner)
    chunk = chunk or max(8, int(math.sqrt(length / 2)))
    n_chunks = -(-length // chunk)
    pad = n_chunks * chunk - length
    if pad:  # padded steps have delta = 0: decay 1 and no input, so states pass through unchanged
        u_p, delta_p = F.pad(u, (0, 0, 0, pad)), F.pad(delta, (0, 0, 0, pad))
        B, C = F.pad(B, (0, 0, 0, pad)), F.pad(C, (0, 0, 0, pad))
    else:
        u_p, delta_p = u, delta
    # (B, n_chunks, chunk, ...) views; step t of every chunk is processed at once
    delta_c = delta_p.reshape(batch, n_chunks, chunk, d_inner)
    du_c = (delta_p * u_p).reshape(batch, n_chunks, chunk, d_inner)
    B_c = B.reshape(batch, n_chunks, chunk, state)
    C_c = C.reshape(batch, n_chunks, chunk, state)

    def step(h, t):
        decay = torch.exp(delta_c[:, :, t, :, None] * A4)
        return torch.addcmul(decay * h, du_c[:, :, t, :, None], B_c[:, :, t, None, :])

    h = u.new_zeros(batch, n_chunks, d_inner, state)
    for t in range(chunk):
        h = step(h, t)
    chunk_decay = torch.exp(delta_c.sum(2)[..., None] * A4)  # (B, n_chunks, d_inner, S)
    h_in = [u.new_zeros(batch, d_inner, state)]
    for c in range(n_chunks - 1):
        h_in.append(torch.addcmul(h[:, c], chunk_decay[:, c], h_in[-1]))
    h = torch.stack(h_in, 1)
    ys = []
    for t in range(chunk):
        h = step(h, t)
        ys.append(torch.einsum("bcds,bcs->bcd", h, C_c[:, :, t]))
    y = torch.stack(ys, 2).reshape(batch, n_chunks * chunk, d_inner)[:, :length]
    return y + u * D3


def scan_backend(u: torch.Tensor) -> str:
    """Which scan runs for tensors like u: "cuda" (mamba-ssm), "numba" or "torch"."""
    if u.is_cuda:
        return "cuda" if _cuda_scan is not None else "torch"
    use_numba = kernels.usable(u) and os.environ.get("SFMCLI_SCAN") != "torch"
    return "numba" if use_numba else "torch"


def selective_scan(u, delta, A, B, C, D):
    """The scan with the best backend for the inputs (see `scan_backend`). A (d, S) or, off CUDA, (B, d, S)."""
    backend = scan_backend(u)
    if backend == "cuda":
        y = _cuda_scan(u.transpose(1, 2).contiguous(), delta.transpose(1, 2).contiguous(), A.contiguous(),
                       B.transpose(1, 2).contiguous(), C.transpose(1, 2).contiguous(), D.float())
        return y.transpose(1, 2)
    if backend == "numba":
        return kernels.selective_scan_numba(u, delta, A, B, C, D)
    return selective_scan_chunked(u, delta, A, B, C, D)


class MambaLayer(nn.Module):
    """One Mamba (S6) layer: in-projection, causal depthwise conv, input-dependent (delta, B, C), scan, gate.

    Input and output (B, L, dim). `directions` = 2 holds two independent parameter sets, the second applied to
    the flipped sequence, and runs both through one scan call (the scan is independent per channel).
    """

    def __init__(self, dim: int, d_state: int, d_conv: int = 4, expand: int = 2, directions: int = 1):
        super().__init__()
        self.directions = directions
        self.d_inner = expand * dim
        self.dt_rank = math.ceil(dim / 16)
        self.d_state = d_state
        inner = directions * self.d_inner
        self.in_proj = nn.ModuleList(nn.Linear(dim, 2 * self.d_inner, bias=False) for _ in range(directions))
        self.conv = nn.Conv1d(inner, inner, d_conv, groups=inner, padding=d_conv - 1)
        self.x_proj = nn.ModuleList(nn.Linear(self.d_inner, self.dt_rank + 2 * d_state, bias=False)
                                    for _ in range(directions))
        self.dt_proj = nn.ModuleList(nn.Linear(self.dt_rank, self.d_inner) for _ in range(directions))
        self.out_proj = nn.ModuleList(nn.Linear(self.d_inner, dim, bias=False) for _ in range(directions))
        # S4D-real initialisation of A and Mamba's log-uniform initial step size in [1e-3, 1e-1]
        self.A_log = nn.Parameter(torch.log(torch.arange(1, d_state + 1, dtype=torch.float32)).repeat(inner, 1))
        self.D = nn.Parameter(torch.ones(inner))
        for proj in self.dt_proj:
            dt = torch.exp(torch.rand(self.d_inner) * (math.log(0.1) - math.log(1e-3)) + math.log(1e-3))
            with torch.no_grad():
                proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, L, dim) -> (B, L, dim); with two directions, the sum of the forward and backward outputs."""
        length = x.shape[1]
        seqs = [x if k == 0 else x.flip(1) for k in range(self.directions)]
        xz = [proj(s) for proj, s in zip(self.in_proj, seqs, strict=True)]
        xs = torch.cat([v[..., : self.d_inner] for v in xz], -1)
        zs = [v[..., self.d_inner:] for v in xz]
        xs = F.silu(self.conv(xs.transpose(1, 2))[..., :length].transpose(1, 2)).contiguous()  # once, for all uses
        deltas, Bs, Cs = [], [], []
        for k in range(self.directions):
            xk = xs[..., k * self.d_inner:(k + 1) * self.d_inner]
            dbc = self.x_proj[k](xk)
            dt, Bk, Ck = dbc.split([self.dt_rank, self.d_state, self.d_state], -1)
            deltas.append(F.softplus(self.dt_proj[k](dt)))
            Bs.append(Bk)
            Cs.append(Ck)
        if self.directions == 1:
            y = selective_scan(xs, deltas[0], -torch.exp(self.A_log), Bs[0], Cs[0], self.D)
            return self.out_proj[0](y * F.silu(zs[0]))
        # both directions in one scan: channels of direction k see its own B and C through a block layout
        y = self._scan_directions(xs, deltas, Bs, Cs)
        out = 0
        for k in range(self.directions):
            yk = y[..., k * self.d_inner:(k + 1) * self.d_inner] * F.silu(zs[k])
            yk = self.out_proj[k](yk)
            out = out + (yk if k == 0 else yk.flip(1))
        return out

    def _scan_directions(self, xs, deltas, Bs, Cs):
        """Scan all directions in one call, stacked along the batch axis, each with its own A and D."""
        batch, d = xs.shape[0], self.d_inner
        A = -torch.exp(self.A_log)
        if scan_backend(xs) == "cuda":
            return torch.cat([selective_scan(xs[..., k * d:(k + 1) * d], deltas[k], A[k * d:(k + 1) * d], Bs[k],
                                             Cs[k], self.D[k * d:(k + 1) * d]) for k in range(self.directions)], -1)
        u = torch.cat(xs.split(d, -1), 0)
        A_b = A.view(self.directions, 1, d, -1).expand(-1, batch, -1, -1).reshape(-1, d, A.shape[-1])
        D_b = self.D.view(self.directions, 1, d).expand(-1, batch, -1).reshape(-1, d)
        y = selective_scan(u, torch.cat(deltas, 0), A_b, torch.cat(Bs, 0), torch.cat(Cs, 0), D_b)
        return torch.cat(y.split(batch, 0), -1)
