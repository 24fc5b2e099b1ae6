"""Local Graph Construction (LGC) block, Section III-B.

C (B, N, c_in) -> MLP embedding F -> ResNet blocks F^R -> k-NN graph in feature space with edge features
[f_i, f_i - f_ij] -> MLP + max pooling over the k neighbours (computed per point, see LGC.forward) -> F^F
(B, N, D), plus the neighbour indices (B, N, k) that SGEA reuses.
"""

from __future__ import annotations

import warnings

import torch
from torch import nn

from sfmcli.model import kernels
from sfmcli.model.layers import PointCN, batch_norm_last, full_precision, gather_neighbors


# fp32: |f_j|^2 - 2 f_i.f_j is a difference of large terms, bf16 would reorder neighbours; the numba selection is fp32
@full_precision
def knn_indices(f: torch.Tensor, k: int) -> torch.Tensor:
    """The k nearest other correspondences of each one in feature space. f (B, N, D) -> (B, N, k) int64."""
    n = f.shape[1]
    k = min(k, n - 1)
    if kernels.usable(f) and k > 0:
        return kernels.knn_smallest(f, k)
    # |f_j|^2 - 2 f_i.f_j: the squared distance less |f_i|^2, which is constant along a row and cannot change it
    dist = torch.baddbmm((f * f).sum(-1)[:, None, :], f, f.transpose(1, 2), alpha=-2)
    dist.diagonal(dim1=1, dim2=2).fill_(float("inf"))  # j != i
    return dist.topk(k, dim=-1, largest=False).indices


class LGC(nn.Module):
    """Embedding, ResNet blocks and the explicit local graph with EdgeConv-style fusion."""

    def __init__(self, c_in: int, dim: int, knn: int, resnet_blocks: int):
        super().__init__()
        self.knn = knn
        self.embed = nn.Linear(c_in, dim)
        self.resnet = nn.Sequential(*(PointCN(dim) for _ in range(resnet_blocks)))
        # First edge layer W [f_i, f_i - f_ij] = (W_a + W_b) f_i - W_b f_ij: exact, and computed per point.
        self.edge_center = nn.Linear(dim, dim)
        self.edge_neighbor = nn.Linear(dim, dim, bias=False)
        self.edge_bn = nn.BatchNorm1d(dim)
        # Vague in the paper ("MLPs" then max pooling): one layer before the max, one after it.
        self.fuse = nn.Linear(dim, dim)
        self.fuse_bn = nn.BatchNorm1d(dim)

    def forward(self, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """c (B, N, c_in) -> F^F (B, N, D), neighbour indices (B, N, k)."""
        f_r = self.resnet(self.embed(c))
        idx = knn_indices(f_r.detach(), self.knn)
        center, neighbor = self.edge_center(f_r), self.edge_neighbor(f_r)
        bn = self.edge_bn
        if self.training:
            mean, var = edge_statistics(center, neighbor, idx)
            _update_running_statistics(bn, mean, var, idx.numel())
        else:
            mean, var = bn.running_mean, bn.running_var
        # The BatchNorm is the affine a x + b and relu is monotone, so max_k relu(a (c - n_k) + b) =
        # relu(a c - min_k (a n_k) + b): one reduction over the k neighbours, the (B, N, k, D) edges never formed.
        a = bn.weight * torch.rsqrt(var + bn.eps)
        b = bn.bias - a * mean
        scaled = neighbor * a
        if kernels.usable(scaled):
            low = kernels.neighbor_min(scaled, idx)
        else:
            low = gather_neighbors(scaled, idx).amin(2)
        edge = torch.relu(a * center - low + b)
        # A residual to F^R (not in the paper's equation) keeps the embedding reachable for deeper blocks.
        f_f = torch.relu(batch_norm_last(self.fuse_bn, self.fuse(edge))) + f_r
        return f_f, idx


@full_precision
def edge_statistics(center: torch.Tensor, neighbor: torch.Tensor,
                    idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and (biased) variance per channel of the B N k edge values c_i - n_j, j in idx[i], as a BatchNorm in
    training mode takes them, without forming the edges: c, n (B, N, D), idx (B, N, k) -> (D,), (D,).

    With c' and n' centred on their edge means, var = (k sum c'^2 + sum_j deg_j n'_j^2 - 2 sum_i c'_i . S_i) / (B N k),
    S_i = sum_k n'_j: one sparse product of the (B N, B N) neighbour matrix with n'.
    """
    batch, n, d = center.shape
    k = idx.shape[-1]
    edges = batch * n * k
    cols = (idx + torch.arange(batch, device=idx.device).view(batch, 1, 1) * n).reshape(-1)
    deg = torch.bincount(cols, minlength=batch * n).to(center.dtype)[:, None]
    c2, n2 = center.reshape(-1, d), neighbor.reshape(-1, d)
    c0 = c2 - c2.mean(0)
    n_mean = (deg * n2).sum(0) / edges
    n0 = n2 - n_mean
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
        adjacency = torch.sparse_csr_tensor(torch.arange(0, edges + 1, k, device=idx.device), cols,
                                            torch.ones(edges, dtype=center.dtype, device=idx.device),
                                            (batch * n, batch * n))
        s = adjacency @ n0
    var = (k * c0.square().sum(0) + (deg * n0.square()).sum(0) - 2 * (c0 * s).sum(0)) / edges
    return c2.mean(0) - n_mean, var.clamp(min=0)


def _update_running_statistics(bn: nn.BatchNorm1d, mean: torch.Tensor, var: torch.Tensor, count: int) -> None:
    """What nn.BatchNorm1d does to its running statistics in training mode, for batch statistics of `count` values
    per channel (the running variance is the unbiased one)."""
    if not bn.track_running_stats:
        return
    with torch.no_grad():
        bn.num_batches_tracked += 1
        momentum = 1.0 / float(bn.num_batches_tracked) if bn.momentum is None else bn.momentum
        bn.running_mean.lerp_(mean.to(bn.running_mean.dtype), momentum)
        bn.running_var.lerp_((var * count / max(count - 1, 1)).to(bn.running_var.dtype), momentum)
