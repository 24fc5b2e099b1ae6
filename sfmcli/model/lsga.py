"""Local Spectral-Geometric Attention (LSGA) block, Section III-C: SGEA followed by SSCM.

SGEA: Fourier features of the neighbours' relative coordinates drive a local attention over the k-NN graph.
SSCM: DiffPool into m clusters, the cluster-induced permutation Pi, a bidirectional Mamba over the Pi-ordered
points (F^G), BiCSM over the clusters (F^L) and the multi-scale interaction (points query clusters) -> F^GL.
All features are (B, N, D); coordinates (B, N, 4).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from sfmcli.model import kernels
from sfmcli.model.layers import (
    MLP,
    full_precision,
    gather_neighbors,
    gather_points,
    matmul_dtype,
    softmax,
    sum_over_points,
)
from sfmcli.model.ssm import MambaLayer

POINT_BLOCK = 512  # points per block of SGEA's edge computations at inference (about 5 MB of edge tensors each)


class SGEA(nn.Module):
    """Spectral-Geometric Encoding and Attention.

    E_freq = [sin(2 pi B dC), cos(2 pi B dC)] (B, N, k, 2 d_f); E_geo = MLP(E_freq) (B, N, k, D);
    Q = W_Q F^F, K/V = W_K/W_V (F^F_N + E_geo); A = softmax_k(Q.K / sqrt(D)); F^A = sum_k A V;
    F^M = LayerNorm(MLP(F^F + F^A)).
    """

    def __init__(self, dim: int, fourier_dim: int, sigma: float, seed: int = 0):
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        self.register_buffer("B", torch.randn(fourier_dim, 4, generator=gen) * sigma)  # fixed, not trained
        self.geo1 = nn.Linear(2 * fourier_dim, dim)
        self.geo2 = nn.Linear(dim, dim)
        self.q = nn.Linear(dim, dim, bias=False)
        self.k = nn.Linear(dim, dim, bias=False)
        self.v = nn.Linear(dim, dim, bias=False)
        self.mlp = MLP(dim, dim, dim)
        self.norm = nn.LayerNorm(dim)

    def forward(self, f_f: torch.Tensor, coords: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """f_f (B, N, D), coords (B, N, 4), idx (B, N, k) -> F^M (B, N, D)."""
        d = f_f.shape[-1]
        # E_geo = geo2(h) is linear in h, so K = W_K(F_N + geo2(h)) and V likewise are never formed per edge:
        # Q.K = (W_K^T Q).(F_N + W2 h + b2) and sum_k A V = W_V(sum_k A F_N + W2 sum_k A h + b2). Exact, O(N k D).
        q = self.q(f_f) @ self.k.weight / math.sqrt(d)  # W_K^T Q, (B, N, D)
        q_h = q @ self.geo2.weight  # (B, N, D) acting on h
        n = f_f.shape[1]
        if not torch.is_grad_enabled() and kernels.usable(f_f) and matmul_dtype(f_f) == torch.float32:
            agg_f, agg_h = self._aggregate_compiled(f_f, coords, idx, q, q_h)
        else:
            # inference: blocks of points, so that the (block, k, D) edge tensors stay in the CPU's cache
            step = n if torch.is_grad_enabled() else POINT_BLOCK
            parts = [self._aggregate(f_f, coords, idx, q, q_h, slice(s, s + step)) for s in range(0, n, step)]
            agg_f, agg_h = (torch.cat(t, 1) if len(t) > 1 else t[0] for t in zip(*parts, strict=True))
        f_a = self.v(agg_f + self.geo2(agg_h))
        return self.norm(self.mlp(f_f + f_a))

    def _aggregate(self, f_f: torch.Tensor, coords: torch.Tensor, idx: torch.Tensor, q: torch.Tensor,
                   q_h: torch.Tensor, rows: slice) -> tuple[torch.Tensor, torch.Tensor]:
        """Attention of the points `rows` over their neighbours: sum_k A F_N and sum_k A h, (B, n, D) each.
        f_f (B, N, D), coords (B, N, 4), idx (B, N, k), q and q_h (B, N, D) as in `forward`."""
        idx, q, q_h = idx[:, rows], q[:, rows], q_h[:, rows]
        dc = gather_neighbors(coords, idx) - coords[:, rows, None, :]  # (B, n, k, 4)
        phase = _fourier_phase(dc, self.B)
        if torch.is_grad_enabled():
            h = torch.relu(self.geo1(torch.cat([phase.sin(), phase.cos()], -1)))  # (B, n, k, D)
        else:  # the same without the concatenated copy, and with the bias and ReLU in place
            df = phase.shape[-1]
            feats = phase.new_empty(*phase.shape[:-1], 2 * df, dtype=matmul_dtype(phase))  # what geo1 reads
            torch.sin(phase, out=feats[..., :df])
            torch.cos(phase, out=feats[..., df:])
            h = (feats.view(-1, 2 * df) @ self.geo1.weight.t()).add_(self.geo1.bias).relu_()
            h = h.view(*phase.shape[:-1], -1)
        if torch.is_grad_enabled() and kernels.usable(h.float()) and rows == slice(0, f_f.shape[1]):
            # training: without the (B, N, k, D) gather of F_N; in float32 under bf16 autocast too (the kernels'
            # dtype; a cast of h costs less than the bf16 batched products it replaces)
            return kernels.attend_all(f_f.float(), h.float(), idx, q.float(), q_h.float())
        f_n = gather_neighbors(f_f, idx)  # (B, n, k, D)
        logits = (f_n @ q[..., None]).squeeze(-1) + (h @ q_h[..., None]).squeeze(-1)
        attn = softmax(logits, -1)  # (B, n, k); the bias term q.b2 is the same for all k and cancels
        agg_f = (attn[..., None, :] @ f_n).squeeze(-2)  # sum_k A F_N as a batched product: 8x faster than mul+sum
        return agg_f, (attn[..., None, :] @ h).squeeze(-2)

    def _aggregate_compiled(self, f_f: torch.Tensor, coords: torch.Tensor, idx: torch.Tensor, q: torch.Tensor,
                            q_h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`_aggregate` over all points with the compiled kernels (float32 CPU inference), the same inputs and
        outputs. The phase is linear in dC, so an edge's is p_j - p_i of the points' phases p = 2 pi C B^T, and its
        sin and cos follow from the points' by the angle-difference formulas: no per-edge sin, cos or gather."""
        phase = _fourier_phase(coords, self.B)  # (B, N, d_f)
        sin_p, cos_p = phase.sin(), phase.cos()
        batch, n, d = f_f.shape
        agg_f, agg_h = torch.empty_like(f_f), torch.empty_like(f_f)
        w1, b1 = self.geo1.weight.t(), self.geo1.bias
        for start in range(0, n, POINT_BLOCK):
            rows = slice(start, start + POINT_BLOCK)
            feats = kernels.fourier_edges(sin_p, cos_p, idx, rows)  # (B, n_block, k, 2 d_f)
            h = (feats.view(-1, feats.shape[-1]) @ w1).add_(b1).relu_().view(*feats.shape[:-1], d)
            kernels.attend(f_f, h, idx, q, q_h, rows, agg_f, agg_h)
        return agg_f, agg_h


# fp32: 2 pi B dC reaches tens of radians, where bf16's spacing (0.06 rad at 16) would blur sin and cos
@full_precision
def _fourier_phase(dc: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """2 pi dC B^T: dc (..., 4), B (d_f, 4) -> (..., d_f)."""
    return 2 * math.pi * dc @ B.t()


class DiffPool(nn.Module):
    """Differentiable pooling into m clusters. F (B, N, D) -> G^C (B, m, D), assignment logits S (B, N, m)."""

    def __init__(self, dim: int, num_clusters: int):
        super().__init__()
        self.assign = nn.Linear(dim, num_clusters)

    def forward(self, f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        s = self.assign(f)
        # Each cluster is a convex combination of points (softmax over N, as OANet's DiffPool), so the cluster
        # features keep the scale of point features whatever N is.
        g = sum_over_points(softmax(s, 1), f)
        return g, s


def cluster_order(s: torch.Tensor, by: str = "assignment") -> torch.Tensor:
    """Order(S): the permutation grouping points by cluster slot, most confident first within a slot.

    s (B, N, m) assignment logits -> perm (B, N) int64, so that Pi(F) = F[perm]. `by`: "assignment" gives each
    point the slot whose pooling weight (DiffPool's softmax over the N points) is largest, the order consistent
    with the pooling; "logits" the argmax of the raw logits over the m slots (softmax over m for the confidence).
    """
    if by == "assignment":
        s = s - torch.logsumexp(s, 1, keepdim=True)  # log of the pooling weights, softmax over N
    elif by != "logits":
        raise ValueError(f"unknown cluster order {by!r}; expected 'assignment' or 'logits'")
    prob = torch.softmax(s, -1)
    conf, slot = prob.max(-1)
    return torch.argsort(slot.to(prob.dtype) * 2 + (1 - conf), dim=1)


def permute(f: torch.Tensor, perm: torch.Tensor) -> torch.Tensor:
    """Pi(F): f (B, N, D) reordered by perm (B, N)."""
    return gather_points(f, perm)


def unpermute(f: torch.Tensor, perm: torch.Tensor) -> torch.Tensor:
    """Pi^-1(F): undo `permute` for f (B, N, D)."""
    out = torch.empty_like(f)
    out.scatter_(1, perm[..., None].expand_as(f), f)
    return out


class BiMamba(nn.Module):
    """Pre-norm bidirectional Mamba with a residual: x + Mamba_f(LN x) + Flip(Mamba_b(Flip(LN x))). (B, L, D)."""

    def __init__(self, dim: int, d_state: int, d_conv: int, expand: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.mamba = MambaLayer(dim, d_state, d_conv, expand, directions=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.mamba(self.norm(x))


class BiCSM(nn.Module):
    """Bidirectional Cluster Spatial Mamba over the m clusters, G^C (B, m, D) -> F^BiCSM (B, m, D).

    A perceptron along the spatial (cluster) axis with weights shared over channels, LayerNorm, bidirectional Mamba
    along the cluster sequence, channel MLP, with skip connections.
    """

    def __init__(self, dim: int, num_clusters: int, d_state: int, d_conv: int, expand: int):
        super().__init__()
        self.spatial = nn.Linear(num_clusters, num_clusters)  # the weight-sharing perceptron across clusters
        self.bimamba = BiMamba(dim, d_state, d_conv, expand)
        self.channel = MLP(dim, dim, dim)

    def forward(self, g: torch.Tensor) -> torch.Tensor:
        y = g + self.spatial(g.transpose(1, 2)).transpose(1, 2)
        y = self.bimamba(y)  # pre-LayerNorm, bidirectional Mamba, skip
        return y + self.channel(y)


class SSCM(nn.Module):
    """Spectral-Spatial Cluster Mamba: F^M (B, N, D) -> F^GL (B, N, D) and the permutation Pi (B, N)."""

    def __init__(self, dim: int, num_clusters: int, d_state: int, d_conv: int, expand: int,
                 order: str = "assignment"):
        super().__init__()
        self.order = order
        self.pool = DiffPool(dim, num_clusters)
        self.bimamba = BiMamba(dim, d_state, d_conv, expand)
        self.bicsm = BiCSM(dim, num_clusters, d_state, d_conv, expand)
        self.norm = nn.LayerNorm(dim)

    def forward(self, f_m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        g_c, s = self.pool(f_m)
        perm = cluster_order(s.detach(), self.order)
        f_g = unpermute(self.bimamba(permute(f_m, perm)), perm)
        f_l = self.bicsm(g_c)
        # Multi-scale interaction: points (F^G) query clusters (F^L): F^I = F^L softmax(F^L^T F^G / sqrt(D)).
        attn = softmax(f_g @ f_l.transpose(1, 2) / math.sqrt(f_m.shape[-1]), -1)  # (B, N, m)
        f_i = attn @ f_l
        # Paper: LayerNorm(F^M + F^I). F^G = F^M + BiMamba(...) through its residual, so using F^G keeps the
        # global branch in the output as well.
        return self.norm(f_g + f_i), perm


class LSGA(nn.Module):
    """SGEA then SSCM. (F^F, C, knn idx) -> (F^GL, Pi)."""

    def __init__(self, dim: int, fourier_dim: int, sigma: float, num_clusters: int, d_state: int, d_conv: int,
                 expand: int, order: str = "assignment"):
        super().__init__()
        self.sgea = SGEA(dim, fourier_dim, sigma)
        self.sscm = SSCM(dim, num_clusters, d_state, d_conv, expand, order)

    def forward(self, f_f, coords, idx):
        return self.sscm(self.sgea(f_f, coords, idx))
