"""Local Graph Construction (LGC) block, Section III-B.

C (B, N, c_in) -> MLP embedding F -> ResNet blocks F^R -> k-NN graph in feature space with edge features
[f_i, f_i - f_ij] -> MLP + max pooling over the k neighbours -> F^F (B, N, D), plus the neighbour indices
(B, N, k) that SGEA reuses.
"""

from __future__ import annotations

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
        if self.training:
            nbr = gather_neighbors(self.edge_neighbor(f_r), idx)  # (B, N, k, D)
            edge = self.edge_center(f_r)[:, :, None, :] - nbr
            edge = torch.relu(batch_norm_last(self.edge_bn, edge)).amax(2)
        else:
            # Inference: the BatchNorm is the affine a x + b and relu is monotone, so
            # max_k relu(a (c - n_k) + b) = relu(a c - min_k (a n_k) + b): one reduction over the k neighbours.
            bn = self.edge_bn
            a = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
            b = bn.bias - a * bn.running_mean
            scaled = self.edge_neighbor(f_r) * a
            if kernels.usable(scaled):
                low = kernels.neighbor_min(scaled, idx)
            else:
                low = gather_neighbors(scaled, idx).amin(2)
            edge = torch.relu(a * self.edge_center(f_r) - low + b)
        # A residual to F^R (not in the paper's equation) keeps the embedding reachable for deeper blocks.
        f_f = torch.relu(batch_norm_last(self.fuse_bn, self.fuse(edge))) + f_r
        return f_f, idx
