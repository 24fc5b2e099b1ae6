"""Compiled CPU kernels (numba): the selective scan of `sfmcli.model.ssm` (forward and backward), the k-NN
selection of `sfmcli.model.lgc`, and the per-point edge work of LGC and SGEA at inference.

The scan: same recurrence and shapes as `ssm.selective_scan_reference`:
    h_t = exp(delta_t A) h_{t-1} + delta_t B_t u_t,   y_t = C_t . h_t + D u_t.
Each kernel job owns one batch entry and a block of channels and walks the sequence once, keeping its states in
a small (S, block) buffer, so nothing of size (B, L, d_inner, S) is ever stored. The exponential is a degree-6
polynomial after range reduction (relative error < 3e-7 on the recurrence's range), written so that the
channel loop vectorises. The backward pass recomputes states chunk by chunk from the states saved at chunk
starts (1/chunk of the full state tensor). `available()` says whether numba imported; `ssm.selective_scan`
dispatches here for float32 CPU tensors, in every command and in the API alike, so that one input gives one result
(PyTorch's scan agrees to about 1e-6 but can flip a kept / dropped decision at a threshold). SFMCLI_KERNELS=torch
is for comparisons only: numba is not imported and PyTorch runs both.

The k-NN selection keeps, per row of f f^T, the k smallest |f_j|^2 - 2 f_i.f_j off the diagonal with a bounded
insertion sort (one pass over the row), several times faster than a full torch.topk on the CPU. The inference
kernels of LGC and SGEA (`neighbor_min`, `fourier_edges`, `attend`) work per point on its k neighbours' rows,
so that the (B, N, k, D) gathers of the PyTorch path are never formed.
"""

from __future__ import annotations

import os
import threading

import numpy as np
import torch

if os.environ.get("SFMCLI_KERNELS") == "torch":
    # PyTorch alone: importing numba and loading the cached kernels costs more than they save on one small forward
    numba = None
else:
    try:
        import numba
    except Exception:  # noqa: BLE001 - any import failure means "not available"; ssm falls back to PyTorch
        numba = None
if numba is not None:
    if "NUMBA_THREADING_LAYER" not in os.environ:
        # numba's OpenMP layer shares (and spins on) torch's OpenMP threads and slowed torch's own ops by a third
        # on 2 cores; the plain pthread work queue does not. It is not re-entrant, hence _LOCK.
        numba.config.THREADING_LAYER = "workqueue"

_LOCK = threading.Lock()

CHUNK = 64  # backward recomputation chunk (steps)
# channels per scan job at most: longer channel loops vectorise better (L = 2000, d_inner 256, one thread: forward
# 6.5 ms at 64, 5.3 at 256; backward at L = 1000, batch 8: 36 -> 27 ms); the forward's bits do not depend on it
BLOCK = 256

if numba is not None:
    # NaN and inf keep their IEEE meaning (the training NaN guard relies on them propagating)
    _FLAGS = {"reassoc", "contract", "nsz", "arcp"}

    @numba.njit(inline="always", fastmath=_FLAGS)
    def _exp_parts(x):
        """exp(x) = p * 2**k for x clamped to [-87, 88]: returns (p, the float32 bit pattern of 2**k)."""
        x = min(max(x, np.float32(-87.0)), np.float32(88.0))
        k = np.floor(x * np.float32(1.4426950408889634) + np.float32(0.5))
        r = x - k * np.float32(0.693145751953125) - k * np.float32(1.428606765330187e-06)
        p = np.float32(1.0 / 120) + r * np.float32(1.0 / 720)  # Horner: 1 + r + r^2/2 + ... + r^6/720
        p = np.float32(1.0 / 6) + r * (np.float32(1.0 / 24) + r * p)
        p = np.float32(1.0) + r * (np.float32(1.0) + r * (np.float32(0.5) + r * p))
        return p, (np.int32(k) + np.int32(127)) << np.int32(23)

    @numba.njit(parallel=True, fastmath=_FLAGS, boundscheck=False, cache=True)
    def _forward(u, delta, At, B, C, D, block, chunk, y, h_save, gate):
        """u, delta (Bt, L, d); At (Ab, S, d); B, C (Bt, L, S); D (Ab, d) -> y (Bt, L, d) in place.

        With h_save of shape (Bt, ceil(L / chunk), S, d), the state entering every chunk is stored there. With a
        gate xz (Bt, L, 2d) (Mamba's in-projection, z its second half), y is multiplied by silu(z).
        """
        batch, length, d = u.shape
        state = At.shape[1]
        n_blocks = (d + block - 1) // block
        save = h_save.shape[0] > 0
        gated = gate.shape[0] > 0
        for job in numba.prange(batch * n_blocks):
            b = job // n_blocks
            d0 = (job % n_blocks) * block
            n = min(d0 + block, d) - d0
            ab = b if At.shape[0] > 1 else 0
            h = np.zeros((state, block), np.float32)
            du = np.empty(block, np.float32)
            dt = np.empty(block, np.float32)
            acc = np.empty(block, np.float32)
            a_loc = np.empty((state, block), np.float32)
            p = np.empty(block, np.float32)
            bits = np.empty(block, np.int32)
            scale = bits.view(np.float32)
            for s in range(state):
                for i in range(n):
                    a_loc[s, i] = At[ab, s, d0 + i]
            for t in range(length):
                if save and t % chunk == 0:
                    for s in range(state):
                        for i in range(n):
                            h_save[b, t // chunk, s, d0 + i] = h[s, i]
                for i in range(n):
                    dt[i] = delta[b, t, d0 + i]
                    du[i] = dt[i] * u[b, t, d0 + i]
                    acc[i] = D[ab, d0 + i] * u[b, t, d0 + i]
                for s in range(state):
                    bs = B[b, t, s]
                    cs = C[b, t, s]
                    for i in range(n):
                        p[i], bits[i] = _exp_parts(dt[i] * a_loc[s, i])
                    for i in range(n):
                        v = p[i] * scale[i] * h[s, i] + du[i] * bs
                        h[s, i] = v
                        acc[i] += v * cs
                if gated:
                    for i in range(n):
                        p[i], bits[i] = _exp_parts(-gate[b, t, d + d0 + i])
                    for i in range(n):
                        z = gate[b, t, d + d0 + i]
                        y[b, t, d0 + i] = acc[i] * z / (np.float32(1.0) + p[i] * scale[i])
                else:
                    for i in range(n):
                        y[b, t, d0 + i] = acc[i]

    @numba.njit(parallel=True, fastmath=_FLAGS, boundscheck=False, cache=True)
    def _backward(u, delta, At, B, C, D, gy, h_save, block, chunk, gu, gdelta, gA, gB, gC, gD):
        """Gradients of the scan. Inputs as in `_forward` plus gy (Bt, L, d) and its h_save. Writes gu, gdelta
        (Bt, L, d), gA (Bt, S, d), gD (Bt, d) per batch entry, and gB, gC (n_blocks, Bt, L, S) per channel block
        (the caller sums the blocks, and the batch entries where A and D are shared)."""
        batch, length, d = u.shape
        state = At.shape[1]
        n_blocks = (d + block - 1) // block
        n_chunks = h_save.shape[1]
        for job in numba.prange(batch * n_blocks):
            b = job // n_blocks
            blk = job % n_blocks
            d0 = blk * block
            n = min(d0 + block, d) - d0
            ab = b if At.shape[0] > 1 else 0
            # job-local, contiguous buffers so that every channel loop vectorises
            hs = np.empty((chunk + 1, state, block), np.float32)  # h_{t-1}, h_t, ... inside the chunk
            decay = np.empty((chunk, state, block), np.float32)
            a_loc = np.empty((state, block), np.float32)
            gh = np.zeros((state, block), np.float32)
            ga_sum = np.zeros((state, block), np.float32)
            gd_sum = np.zeros(block, np.float32)
            g_t, dt_t, u_t = np.empty(block, np.float32), np.empty(block, np.float32), np.empty(block, np.float32)
            gdl, gul, d_loc = np.empty(block, np.float32), np.empty(block, np.float32), np.empty(block, np.float32)
            p = np.empty(block, np.float32)
            bits = np.empty(block, np.int32)
            scale = bits.view(np.float32)
            for i in range(n):
                d_loc[i] = D[ab, d0 + i]
                for s in range(state):
                    a_loc[s, i] = At[ab, s, d0 + i]
            for c in range(n_chunks - 1, -1, -1):
                t0 = c * chunk
                t1 = min(t0 + chunk, length)
                for s in range(state):
                    for i in range(n):
                        hs[0, s, i] = h_save[b, c, s, d0 + i]
                for t in range(t0, t1):  # recompute the chunk's states and decays
                    k = t - t0
                    for i in range(n):
                        dt_t[i] = delta[b, t, d0 + i]
                        u_t[i] = dt_t[i] * u[b, t, d0 + i]
                    for s in range(state):
                        bs = B[b, t, s]
                        for i in range(n):
                            p[i], bits[i] = _exp_parts(dt_t[i] * a_loc[s, i])
                        for i in range(n):
                            a = p[i] * scale[i]
                            decay[k, s, i] = a
                            hs[k + 1, s, i] = a * hs[k, s, i] + u_t[i] * bs
                for t in range(t1 - 1, t0 - 1, -1):
                    k = t - t0
                    for i in range(n):
                        g_t[i] = gy[b, t, d0 + i]
                        dt_t[i] = delta[b, t, d0 + i]
                        u_t[i] = u[b, t, d0 + i]
                        gd_sum[i] += g_t[i] * u_t[i]
                        gul[i] = g_t[i] * d_loc[i]
                        gdl[i] = 0.0
                    for s in range(state):
                        bs = B[b, t, s]
                        cs = C[b, t, s]
                        acc_b = np.float32(0.0)
                        acc_c = np.float32(0.0)
                        for i in range(n):
                            acc_c += g_t[i] * hs[k + 1, s, i]
                            ghv = gh[s, i] + g_t[i] * cs  # dL/dh_t, complete now
                            ga = ghv * hs[k, s, i] * decay[k, s, i]  # through a_t = exp(dt A)
                            gdl[i] += ga * a_loc[s, i] + ghv * u_t[i] * bs
                            ga_sum[s, i] += ga * dt_t[i]
                            gul[i] += ghv * dt_t[i] * bs
                            acc_b += ghv * dt_t[i] * u_t[i]
                            gh[s, i] = ghv * decay[k, s, i]  # carried to h_{t-1}
                        gB[blk, b, t, s] = acc_b
                        gC[blk, b, t, s] = acc_c
                    for i in range(n):
                        gdelta[b, t, d0 + i] = gdl[i]
                        gu[b, t, d0 + i] = gul[i]
            for i in range(n):
                gD[b, d0 + i] = gd_sum[i]
                for s in range(state):
                    gA[b, s, d0 + i] = ga_sum[s, i]

    @numba.njit(parallel=True, fastmath=_FLAGS, boundscheck=False, cache=True)
    def _conv_silu(xz, w, bias, out):
        """Mamba's depthwise causal convolution and SiLU: xz (K, Bt, L, 2d) (x its first half), w (K, width, d),
        bias (K, d) -> out (K, Bt, L, d) = silu(bias + sum_j w_j x_(t - width + 1 + j)), zeros before the start."""
        k_dirs, batch, length, d = out.shape
        width = w.shape[1]
        for job in numba.prange(k_dirs * batch):
            kd = job // batch
            b = job % batch
            acc = np.empty(d, np.float32)
            p = np.empty(d, np.float32)
            bits = np.empty(d, np.int32)
            scale = bits.view(np.float32)
            for t in range(length):
                for c in range(d):
                    acc[c] = bias[kd, c]
                for j in range(width):
                    src = t - width + 1 + j
                    if src >= 0:
                        for c in range(d):
                            acc[c] += w[kd, j, c] * xz[kd, b, src, c]
                for c in range(d):
                    p[c], bits[c] = _exp_parts(-acc[c])
                for c in range(d):
                    out[kd, b, t, c] = acc[c] / (np.float32(1.0) + p[c] * scale[c])

    @numba.njit(parallel=True, boundscheck=False, cache=True)
    def _knn(gram, sq, k, out):
        """gram (Bt, N, N) = f f^T, sq (Bt, N) = |f|^2 -> out (Bt, N, k) int64: per row i the k smallest
        sq_j - 2 gram_ij (the squared distance less |f_i|^2, constant along the row), j != i, ascending."""
        batch, n, _ = gram.shape
        for job in numba.prange(batch * n):
            b = job // n
            i = job % n
            vals = np.full(k, np.inf, np.float32)
            idx = np.zeros(k, np.int64)
            filled = 0
            for j in range(n):
                v = sq[b, j] - np.float32(2.0) * gram[b, i, j]
                if j == i or (filled == k and not v < vals[k - 1]):
                    continue
                pos = min(filled, k - 1)
                while pos > 0 and vals[pos - 1] > v:
                    vals[pos] = vals[pos - 1]
                    idx[pos] = idx[pos - 1]
                    pos -= 1
                vals[pos] = v
                idx[pos] = j
                filled = min(filled + 1, k)
            for m in range(k):
                out[b, i, m] = idx[m]

    @numba.njit(parallel=True, fastmath=_FLAGS, boundscheck=False, cache=True)
    def _neighbor_min(x, idx, out, arg):
        """x (Bt, N, D), idx (Bt, N, k) -> out (Bt, N, D): the minimum over the k neighbours' rows, and arg (Bt, N,
        D) int64: the row it came from (the first of equal ones)."""
        batch, n, k = idx.shape
        d = x.shape[2]
        for job in numba.prange(batch * n):
            b = job // n
            i = job % n
            j0 = idx[b, i, 0]
            for c in range(d):
                out[b, i, c] = x[b, j0, c]
                arg[b, i, c] = j0
            for m in range(1, k):
                j = idx[b, i, m]
                for c in range(d):
                    if x[b, j, c] < out[b, i, c]:
                        out[b, i, c] = x[b, j, c]
                        arg[b, i, c] = j

    @numba.njit(parallel=True, fastmath=_FLAGS, boundscheck=False, cache=True)
    def _fourier_edges(sin_p, cos_p, idx, r0, out):
        """Fourier features of the edges of points r0.. r0 + n: sin_p, cos_p (Bt, N, F) of the points' phases,
        idx (Bt, N, k) -> out (Bt, n, k, 2F) = [sin(p_j - p_i), cos(p_j - p_i)] by the angle-difference formulas."""
        batch, n, k, _ = out.shape
        f = sin_p.shape[2]
        for job in numba.prange(batch * n):
            b = job // n
            i = r0 + job % n
            for m in range(k):
                j = idx[b, i, m]
                for c in range(f):
                    out[b, i - r0, m, c] = sin_p[b, j, c] * cos_p[b, i, c] - cos_p[b, j, c] * sin_p[b, i, c]
                    out[b, i - r0, m, f + c] = cos_p[b, j, c] * cos_p[b, i, c] + sin_p[b, j, c] * sin_p[b, i, c]

    @numba.njit(inline="always", fastmath=_FLAGS, boundscheck=False)
    def _edge_dots(f, h, idx, u, v, b, i, r, out):
        """out[m] = f[b, j_m] . u[b, i] + h[b, r, m] . v[b, i] over the k neighbours j_m = idx[b, i, m] of point i
        (r: its row of h)."""
        for m in range(idx.shape[2]):
            j = idx[b, i, m]
            acc = np.float32(0.0)
            for c in range(f.shape[2]):
                acc += f[b, j, c] * u[b, i, c] + h[b, r, m, c] * v[b, i, c]
            out[m] = acc

    @numba.njit(parallel=True, fastmath=_FLAGS, boundscheck=False, cache=True)
    def _attend(f, h, idx, q, q_h, r0, agg_f, agg_h, attn):
        """SGEA's attention of points r0.. r0 + n over their k neighbours. f (Bt, N, D), h (Bt, n, k, D), idx
        (Bt, N, k), q and q_h (Bt, N, D) -> agg_f = sum_k A f_j and agg_h = sum_k A h_ij (Bt, N, D), rows r0..,
        with A = softmax_k(f_j . q_i + h_ij . q_h_i) and weights below float32's smallest normal set to zero;
        A itself goes to attn (Bt, n, k)."""
        batch, n, k, d = h.shape
        tiny = np.float32(1.1754944e-38)
        for job in numba.prange(batch * n):
            b = job // n
            r = job % n
            i = r0 + r
            w = np.empty(k, np.float32)
            _edge_dots(f, h, idx, q, q_h, b, i, r, w)
            top = w.max()
            total = np.float32(0.0)
            for m in range(k):
                w[m] = np.exp(w[m] - top)
                total += w[m]
            for c in range(d):
                agg_f[b, i, c] = 0.0
                agg_h[b, i, c] = 0.0
            for m in range(k):
                a = w[m] / total
                if a < tiny:
                    a = np.float32(0.0)
                attn[b, r, m] = a
                j = idx[b, i, m]
                for c in range(d):
                    agg_f[b, i, c] += a * f[b, j, c]
                    agg_h[b, i, c] += a * h[b, r, m, c]

    @numba.njit(parallel=True, fastmath=_FLAGS, boundscheck=False, cache=True)
    def _attend_backward(f, h, idx, q, q_h, attn, g_f, g_h, g_hedge, g_q, g_qh, g_logit):
        """The gradients of `_attend` over all points (r0 = 0) from those of agg_f and agg_h (g_f, g_h (Bt, N, D)):
        g_hedge (Bt, N, k, D) of h, g_q and g_qh (Bt, N, D), and g_logit (Bt, N, k) of the attention logits (what
        `_attend_backward_f` turns into f's gradient). A' = A (dA - sum_k A dA), dA_k = f_j . g_f + h_k . g_h."""
        batch, n, k, d = h.shape
        for job in numba.prange(batch * n):
            b = job // n
            i = job % n
            da = np.empty(k, np.float32)
            _edge_dots(f, h, idx, g_f, g_h, b, i, i, da)
            mean = np.float32(0.0)
            for m in range(k):
                mean += attn[b, i, m] * da[m]
            for c in range(d):
                g_q[b, i, c] = 0.0
                g_qh[b, i, c] = 0.0
            for m in range(k):
                a = attn[b, i, m]
                dl = a * (da[m] - mean)
                g_logit[b, i, m] = dl
                j = idx[b, i, m]
                for c in range(d):
                    g_hedge[b, i, m, c] = a * g_h[b, i, c] + dl * q_h[b, i, c]
                    g_q[b, i, c] += dl * f[b, j, c]
                    g_qh[b, i, c] += dl * h[b, i, m, c]

    @numba.njit(parallel=True, fastmath=_FLAGS, boundscheck=False, cache=True)
    def _attend_backward_f(order, start, attn, g_logit, g_f, q, k, g_out):
        """f's gradient in `_attend`: g_out[j] = sum over the edges (i, m) into j of A_im g_f_i + A'_im q_i. The
        edges of batch entry b, as flat indices i * k + m, are order[b, start[b, j]:start[b, j + 1]] (sorted by
        target, so that each job owns one row of g_out)."""
        batch, n, d = g_out.shape
        for job in numba.prange(batch * n):
            b = job // n
            j = job % n
            for c in range(d):
                g_out[b, j, c] = 0.0
            for e in range(start[b, j], start[b, j + 1]):
                edge = order[b, e]
                i = edge // k
                m = edge % k
                a = attn[b, i, m]
                dl = g_logit[b, i, m]
                for c in range(d):
                    g_out[b, j, c] += a * g_f[b, i, c] + dl * q[b, i, c]


def knn_smallest(f: torch.Tensor, k: int) -> torch.Tensor:
    """The k nearest other rows of each row in feature space. f (B, N, D) float32 CPU, k < N -> (B, N, k) int64."""
    _sync_threads()
    f = f.detach().contiguous()
    gram = torch.bmm(f, f.transpose(1, 2)).numpy()
    sq = (f * f).sum(-1).numpy()
    out = np.empty((*f.shape[:2], k), np.int64)
    with _LOCK:
        _knn(gram, sq, k, out)
    return torch.from_numpy(out)


def conv_silu(xz: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """silu(causal depthwise conv(x)) of Mamba layers at inference: xz (K, B, L, 2d) float32 CPU, x its first half;
    weight (K, d, width), bias (K, d) -> (K, B, L, d)."""
    _sync_threads()
    k_dirs, batch, length, two_d = xz.shape
    out = np.empty((k_dirs, batch, length, two_d // 2), np.float32)
    w = weight.detach().transpose(1, 2).contiguous().numpy()
    with _LOCK:
        _conv_silu(xz.contiguous().numpy(), w, bias.detach().contiguous().numpy(), out)
    return torch.from_numpy(out)


class _NeighborMin(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, idx):
        _sync_threads()
        out = np.empty(x.shape, np.float32)
        arg = np.empty(x.shape, np.int64)
        with _LOCK:
            _neighbor_min(x.detach().contiguous().numpy(), idx.contiguous().numpy(), out, arg)
        ctx.save_for_backward(torch.from_numpy(arg))
        ctx.n = x.shape[1]
        return torch.from_numpy(out)

    @staticmethod
    def backward(ctx, g):
        (arg,) = ctx.saved_tensors
        batch, n, d = arg.shape
        flat = (arg + torch.arange(batch).view(batch, 1, 1) * n) * d + torch.arange(d)  # into x (B * N * D)
        grad = torch.zeros(batch * n * d).index_add_(0, flat.reshape(-1), g.reshape(-1))
        return grad.view(batch, n, d), None


def neighbor_min(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """min_k x[idx]: x (B, N, D) float32 CPU, idx (B, N, k) int64 -> (B, N, D), without the (B, N, k, D) gather;
    differentiable in x (the gradient goes to the minimum's row, as amin's does for distinct values)."""
    return _NeighborMin.apply(x, idx)


def fourier_edges(sin_p: torch.Tensor, cos_p: torch.Tensor, idx: torch.Tensor, rows: slice) -> torch.Tensor:
    """[sin(p_j - p_i), cos(p_j - p_i)] of the edges of the points `rows`: sin_p, cos_p (B, N, F) float32 CPU,
    idx (B, N, k) -> (B, n, k, 2F)."""
    _sync_threads()
    batch, n_all, k = idx.shape
    r0, r1, _ = rows.indices(n_all)
    out = np.empty((batch, r1 - r0, k, 2 * sin_p.shape[2]), np.float32)
    with _LOCK:
        _fourier_edges(sin_p.contiguous().numpy(), cos_p.contiguous().numpy(), idx.contiguous().numpy(), r0, out)
    return torch.from_numpy(out)


def attend(f: torch.Tensor, h: torch.Tensor, idx: torch.Tensor, q: torch.Tensor, q_h: torch.Tensor, rows: slice,
           agg_f: torch.Tensor, agg_h: torch.Tensor) -> None:
    """SGEA's attention of the points `rows` (see `_attend`), written into rows of agg_f and agg_h (B, N, D), which
    must be contiguous float32 CPU tensors. f, q, q_h (B, N, D), h (B, n, k, D), idx (B, N, k)."""
    _sync_threads()
    arrays = [t.detach().contiguous().numpy() for t in (f, h, idx, q, q_h)]
    attn = np.empty(h.shape[:3], np.float32)
    with _LOCK:
        _attend(*arrays, rows.indices(idx.shape[1])[0], agg_f.numpy(), agg_h.numpy(), attn)


class _Attend(torch.autograd.Function):
    @staticmethod
    def forward(ctx, f, h, idx, q, q_h):
        _sync_threads()
        f, h, idx, q, q_h = (t.detach().contiguous() for t in (f, h, idx, q, q_h))
        agg_f, agg_h = torch.empty_like(f), torch.empty_like(f)
        attn = torch.empty(h.shape[:3])
        with _LOCK:
            _attend(f.numpy(), h.numpy(), idx.numpy(), q.numpy(), q_h.numpy(), 0, agg_f.numpy(), agg_h.numpy(),
                    attn.numpy())
        ctx.save_for_backward(f, h, idx, q, q_h, attn)
        return agg_f, agg_h

    @staticmethod
    def backward(ctx, g_f, g_h):
        f, h, idx, q, q_h, attn = ctx.saved_tensors
        _sync_threads()
        g_f, g_h = g_f.contiguous(), g_h.contiguous()
        g_hedge, g_q, g_qh = torch.empty_like(h), torch.empty_like(f), torch.empty_like(f)
        g_logit, g_in = torch.empty_like(attn), torch.empty_like(f)
        batch, n, k = idx.shape
        order = torch.argsort(idx.reshape(batch, -1), dim=1, stable=True)  # the edges by target row
        rows = (idx + torch.arange(batch).view(batch, 1, 1) * n).reshape(-1)
        start = torch.zeros(batch, n + 1, dtype=torch.int64)
        start[:, 1:] = torch.bincount(rows, minlength=batch * n).view(batch, n).cumsum(1)
        with _LOCK:
            _attend_backward(f.numpy(), h.numpy(), idx.numpy(), q.numpy(), q_h.numpy(), attn.numpy(), g_f.numpy(),
                             g_h.numpy(), g_hedge.numpy(), g_q.numpy(), g_qh.numpy(), g_logit.numpy())
            _attend_backward_f(order.numpy(), start.numpy(), attn.numpy(), g_logit.numpy(), g_f.numpy(), q.numpy(),
                               k, g_in.numpy())
        return g_in, g_hedge, None, g_q, g_qh


def attend_all(f: torch.Tensor, h: torch.Tensor, idx: torch.Tensor, q: torch.Tensor,
               q_h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """SGEA's attention of every point over its k neighbours, differentiable in f, h, q and q_h (training): float32
    CPU tensors f, q, q_h (B, N, D), h (B, N, k, D), idx (B, N, k) -> (agg_f, agg_h) (B, N, D), as `attend`."""
    return _Attend.apply(f, h, idx, q, q_h)


def available() -> bool:
    """Whether the compiled kernels can be used (numba imported)."""
    return numba is not None


def usable(t: torch.Tensor) -> bool:
    """Whether the kernels apply to tensors like t: numba imported, float32 on the CPU."""
    return numba is not None and t.device.type == "cpu" and t.dtype == torch.float32


def _block(batch: int, d: int) -> int:
    """Channels per kernel job: BLOCK, or fewer when that leaves too few jobs for the threads."""
    threads = numba.get_num_threads()
    block = BLOCK
    while block > 16 and batch * -(-d // block) < 2 * threads:
        block //= 2
    return block


def _as_arrays(u, delta, A, B, C, D):
    """Contiguous float32 numpy views; A -> At (Ab, S, d), D -> (Ab, d)."""
    At = (A if A.dim() == 3 else A[None]).transpose(1, 2)
    D2 = D if D.dim() == 2 else D[None]
    return [t.detach().contiguous().numpy() for t in (u, delta, At, B, C, D2)]


def _sync_threads() -> None:
    """Use as many numba threads as torch does."""
    numba.set_num_threads(max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))


def _run_forward(tensors: tuple, h_save: np.ndarray, gate: np.ndarray) -> torch.Tensor:
    """`_forward` on (u, delta, A, B, C, D) with these h_save and gate arrays -> y (B, L, d_inner)."""
    _sync_threads()
    arrays = _as_arrays(*tensors)
    batch, length, d = tensors[0].shape
    y = np.empty((batch, length, d), np.float32)
    with _LOCK:
        _forward(*arrays, _block(batch, d), CHUNK, y, h_save, gate)
    return torch.from_numpy(y)


class _Scan(torch.autograd.Function):
    @staticmethod
    def forward(ctx, u, delta, A, B, C, D):
        batch, length, d = u.shape
        train = any(ctx.needs_input_grad)
        n_chunks = -(-length // CHUNK)
        h_save = np.empty((batch, n_chunks, A.shape[-1], d) if train else (0, 0, 0, 0), np.float32)
        y = _run_forward((u, delta, A, B, C, D), h_save, _NO_GATE)
        if train:
            ctx.save_for_backward(u, delta, A, B, C, D, torch.from_numpy(h_save))
        return y

    @staticmethod
    def backward(ctx, gy):
        u, delta, A, B, C, D, h_save = ctx.saved_tensors
        _sync_threads()
        arrays = _as_arrays(u, delta, A, B, C, D)
        batch, length, d = u.shape
        state = A.shape[-1]
        block = _block(batch, d)
        n_blocks = -(-d // block)
        gu, gdelta = np.empty((batch, length, d), np.float32), np.empty((batch, length, d), np.float32)
        gA, gD = np.empty((batch, state, d), np.float32), np.empty((batch, d), np.float32)
        gB, gC = np.empty((n_blocks, batch, length, state), np.float32), np.empty((n_blocks, batch, length, state),
                                                                                 np.float32)
        with _LOCK:
            _backward(*arrays, gy.contiguous().numpy(), h_save.numpy(), block, CHUNK, gu, gdelta, gA, gB, gC, gD)
        gA_t = torch.from_numpy(gA).transpose(1, 2)  # (Bt, d, S)
        gD_t = torch.from_numpy(gD)
        if A.dim() == 2:
            gA_t = gA_t.sum(0)
        if D.dim() == 1:
            gD_t = gD_t.sum(0)
        return (torch.from_numpy(gu), torch.from_numpy(gdelta), gA_t.contiguous(),
                torch.from_numpy(gB).sum(0), torch.from_numpy(gC).sum(0), gD_t)


_NO_GATE = np.empty((0, 0, 0), np.float32)


def gated_scan_numba(u, delta, A, B, C, D, xz):
    """The scan's output times silu(z) in one pass, at inference: shapes as `selective_scan_numba`, plus xz
    (B, L, 2 d_inner) whose second half is z. Not differentiable."""
    return _run_forward((u, delta, A, B, C, D), np.empty((0, 0, 0, 0), np.float32), xz.detach().contiguous().numpy())


def selective_scan_numba(u, delta, A, B, C, D):
    """The scan with the compiled kernels (float32 CPU tensors), differentiable. Shapes as
    `ssm.selective_scan_chunked` (A (d, S) or (B, d, S), D (d,) or (B, d)); returns (B, L, d_inner)."""
    return _Scan.apply(u, delta, A, B, C, D)
