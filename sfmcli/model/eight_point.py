"""Differentiable weighted estimators on normalised correspondences x (B, n, 4) = [u0, v0, u1, v1], and the
residuals the full-size verification thresholds.

Conventions: x1^T E x0 = 0 and x1 ~ H x0, in homogeneous normalised coordinates.
"""

from __future__ import annotations

import torch

from sfmcli.model.layers import full_precision


def _smallest_eigvec(rows: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Minimiser of sum_i w_i (rows_i . e)^2 with |e| = 1: rows (B, n, 9), w (B, n) -> (B, 9)."""
    m = rows.transpose(1, 2) @ (w[..., None] * rows)
    _, vecs = torch.linalg.eigh(m.double())  # ascending eigenvalues; double keeps the gradient stable
    return vecs[..., 0].to(rows.dtype)


# fp32: the 9x9 normal matrix sums products of coordinates; bf16 would bury its smallest eigenvector in rounding
@full_precision
def weighted_eight_point(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Weighted eight-point essential matrix. x (B, n, 4), w (B, n) >= 0 -> E (B, 3, 3), unit Frobenius norm."""
    u0, v0, u1, v1 = x.unbind(-1)
    ones = torch.ones_like(u0)
    rows = torch.stack([u1 * u0, u1 * v0, u1, v1 * u0, v1 * v0, v1, u0, v0, ones], -1)
    return _smallest_eigvec(rows, w).view(-1, 3, 3)


@full_precision  # fp32, as the eight-point
def weighted_dlt_homography(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Weighted DLT homography x1 ~ H x0. x (B, n, 4), w (B, n) -> H (B, 3, 3), unit Frobenius norm."""
    u0, v0, u1, v1 = x.unbind(-1)
    z, o = torch.zeros_like(u0), torch.ones_like(u0)
    r1 = torch.stack([u0, v0, o, z, z, z, -u1 * u0, -u1 * v0, -u1], -1)
    r2 = torch.stack([z, z, z, u0, v0, o, -v1 * u0, -v1 * v0, -v1], -1)
    return _smallest_eigvec(torch.cat([r1, r2], 1), torch.cat([w, w], 1)).view(-1, 3, 3)


def _homogeneous(p: torch.Tensor) -> torch.Tensor:
    return torch.cat([p, torch.ones_like(p[..., :1])], -1)


# fp32: residuals near the 1e-4 verification threshold are small differences of O(1) products
@full_precision
def symmetric_epipolar_distance(x: torch.Tensor, E: torch.Tensor, eps: float = 1e-15) -> torch.Tensor:
    """OANet's squared symmetric epipolar distance. x (B, N, 4), E (B, 3, 3) -> (B, N)."""
    p0, p1 = _homogeneous(x[..., :2]), _homogeneous(x[..., 2:])
    ep1 = p0 @ E.transpose(1, 2)  # E p0, (B, N, 3)
    ep0 = p1 @ E  # E^T p1
    d = (p1 * ep1).sum(-1)
    return d * d * (1 / (ep1[..., 0] ** 2 + ep1[..., 1] ** 2 + eps) + 1 / (ep0[..., 0] ** 2 + ep0[..., 1] ** 2 + eps))


@full_precision  # fp32, as the epipolar distance
def symmetric_transfer_error(x: torch.Tensor, H: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Squared symmetric transfer error of a homography. x (B, N, 4), H (B, 3, 3) -> (B, N)."""
    p0, p1 = _homogeneous(x[..., :2]), _homogeneous(x[..., 2:])
    f = p0 @ H.transpose(1, 2)
    b = p1 @ torch.linalg.inv(H).transpose(1, 2)
    f = f[..., :2] / (f[..., 2:] + eps)
    b = b[..., :2] / (b[..., 2:] + eps)
    return ((f - x[..., 2:]) ** 2).sum(-1) + ((b - x[..., :2]) ** 2).sum(-1)


@full_precision  # fp32 in, float64 SVD
def project_to_essential(E: torch.Tensor) -> torch.Tensor:
    """Nearest essential matrix (singular values 1, 1, 0). E (B, 3, 3) -> (B, 3, 3)."""
    u, _, vh = torch.linalg.svd(E.double())
    s = torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64, device=E.device)
    return ((u * s) @ vh).to(E.dtype)
