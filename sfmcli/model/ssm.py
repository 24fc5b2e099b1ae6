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
from sfmcli.model.layers import full_precision, matmul_dtype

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


# fp32: h_t multiplies up to L decays, which bf16's 8-bit mantissa would compound; the numba kernels are fp32
@full_precision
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
        """x (B, L, dim) -> (B, L, dim); with two directions, the sum of the forward and backward outputs.

        The directions are stacked on a leading axis K and every projection is one batched product over it,
        so the sequences stay channels-last from the in-projection to the out-projection (no transposes).
        """
        batch, length, dim = x.shape
        k_dirs, d = self.directions, self.d_inner
        seqs = x[None] if k_dirs == 1 else torch.stack([x, x.flip(1)])  # (K, B, L, dim)
        xz = torch.bmm(seqs.reshape(k_dirs, batch * length, dim), _stacked(self.in_proj))  # (K, B L, 2 d)
        xz = xz.view(k_dirs, batch, length, 2 * d)
        # inference on the CPU: the convolution with its SiLU, and the scan with its gate, each one compiled pass
        fused = not torch.is_grad_enabled() and scan_backend(xz) == "numba" and matmul_dtype(xz) == torch.float32
        if fused:
            u = kernels.conv_silu(xz, self.conv.weight.view(k_dirs, d, -1), self.conv.bias.view(k_dirs, d))
        else:
            u = F.silu(self._causal_conv(xz[..., :d]))  # (K, B, L, d)
        dbc = torch.bmm(u.view(k_dirs, batch * length, d), _stacked(self.x_proj))  # (K, B L, r + 2 S)
        dt, Bm, Cm = dbc.split([self.dt_rank, self.d_state, self.d_state], -1)
        bias = torch.stack([p.bias for p in self.dt_proj])[:, None, :]
        delta = F.softplus(torch.baddbmm(bias, dt, _stacked(self.dt_proj)))  # (K, B L, d)
        y = self._scan(u, delta.view(k_dirs, batch, length, d), Bm.reshape(k_dirs, batch, length, -1),
                       Cm.reshape(k_dirs, batch, length, -1), xz if fused else None)  # (K, B, L, d)
        if not fused:
            y = y * F.silu(xz[..., d:])
        out = torch.bmm(y.view(k_dirs, batch * length, d), _stacked(self.out_proj)).view(k_dirs, batch, length, dim)
        return out[0] if k_dirs == 1 else out[0] + out[1].flip(1)

    def _causal_conv(self, x: torch.Tensor) -> torch.Tensor:
        """The depthwise causal convolution of `self.conv` on channels-last x (K, B, L, d): y_t = b + sum_j
        w_j x_(t - width + 1 + j), zeros before the start (as Conv1d with left padding, without transposes)."""
        k_dirs, d = self.directions, self.d_inner
        width = self.conv.kernel_size[0]
        w = self.conv.weight.view(k_dirs, 1, 1, d, width)
        length = x.shape[2]
        xp = F.pad(x, (0, 0, width - 1, 0))  # (K, B, L + width - 1, d)
        y = torch.addcmul(self.conv.bias.view(k_dirs, 1, 1, d), xp[:, :, width - 1:], w[..., width - 1])
        for j in range(width - 1):
            y = y.addcmul_(xp[:, :, j:j + length], w[..., j])
        return y

    def _scan(self, u, delta, Bm, Cm, gate=None):
        """Scan every direction with its own A and D. u, delta (K, B, L, d), Bm, Cm (K, B, L, S) -> (K, B, L, d).
        Off CUDA all directions go through one call, stacked along the batch axis. With `gate` xz (K, B, L, 2d),
        the numba scan multiplies its output by silu(z) (inference only)."""
        k_dirs, batch, length, d = u.shape
        A = -torch.exp(self.A_log).view(k_dirs, d, -1)
        D = self.D.view(k_dirs, d)
        if scan_backend(u) == "cuda":
            return torch.stack([selective_scan(u[k], delta[k], A[k], Bm[k], Cm[k], D[k]) for k in range(k_dirs)])
        if k_dirs == 1:
            A_b, D_b = A[0], D[0]
        else:
            A_b = A[:, None].expand(-1, batch, -1, -1).reshape(k_dirs * batch, d, -1)
            D_b = D[:, None].expand(-1, batch, -1).reshape(k_dirs * batch, d)
        args = (u.reshape(k_dirs * batch, length, d), delta.reshape(k_dirs * batch, length, d), A_b,
                Bm.reshape(k_dirs * batch, length, -1), Cm.reshape(k_dirs * batch, length, -1), D_b)
        if gate is not None:
            y = kernels.gated_scan_numba(*args, gate.reshape(k_dirs * batch, length, 2 * d))
        else:
            y = selective_scan(*args)
        return y.view(k_dirs, batch, length, d)


def _stacked(layers: nn.ModuleList) -> torch.Tensor:
    """The weights of equally shaped Linear layers as one (K, in, out) tensor for torch.bmm (a transposed view of
    the (K, out, in) stack, which the batched product reads faster than a contiguous copy)."""
    return torch.stack([layer.weight for layer in layers]).transpose(1, 2)
