"""Differentiable weighted estimators on normalised correspondences x (B, n, 4) = [u0, v0, u1, v1], and the
residuals the full-size verification thresholds.

Conventions: x1^T E x0 = 0 and x1 ~ H x0, in homogeneous normalised coordinates.
"""

from __future__ import annotations

import torch

from sfmcli.model.layers import full_precision, sum_over_points


def _smallest_eigvec(rows: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Minimiser of sum_i w_i (rows_i . e)^2 with |e| = 1: rows (B, n, 9), w (B, n) -> (B, 9)."""
    m = sum_over_points(rows, w[..., None] * rows)  # the same whatever the thread count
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


def _hartley(p: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Hartley's normalising similarity (3, 3) of points p (n, 2) with weights w (n,): weighted centroid to the
    origin, mean weighted distance sqrt(2)."""
    w = w / w.sum().clamp_min(1e-300)
    c = (w[:, None] * p).sum(0)
    s = (2.0**0.5) / ((w * (p - c).norm(dim=1)).sum()).clamp_min(1e-12)
    T = torch.eye(3, dtype=p.dtype, device=p.device)
    T[0, 0] = T[1, 1] = s
    T[:2, 2] = -s * c
    return T


def _apply(T: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Points p (n, 2) mapped by the similarity T (3, 3)."""
    return p @ T[:2, :2].T + T[:2, 2]


def _sampson(x: torch.Tensor, E: torch.Tensor) -> torch.Tensor:
    """Squared Sampson error (n,) of x (n, 4) under E (3, 3)."""
    p0, p1 = _homogeneous(x[:, :2]), _homogeneous(x[:, 2:])
    ep1, ep0 = p0 @ E.T, p1 @ E
    d = (p1 * ep1).sum(-1)
    return d * d / (ep1[:, 0] ** 2 + ep1[:, 1] ** 2 + ep0[:, 0] ** 2 + ep0[:, 1] ** 2 + 1e-300)


def _transfer(x: torch.Tensor, H: torch.Tensor) -> torch.Tensor:
    """Squared one-way transfer error (n,) of x (n, 4) under H (3, 3) (inf where a point maps to infinity)."""
    f = _homogeneous(x[:, :2]) @ H.T
    r = ((f[:, :2] / f[:, 2:] - x[:, 2:]) ** 2).sum(-1)
    return torch.nan_to_num(r, nan=float("inf"))


def normalised_fit(x: torch.Tensor, w: torch.Tensor, homography: bool = False) -> torch.Tensor:
    """The Hartley-normalised weighted eight-point E (projected to singular values 1, 1, 0) or DLT H of x (n, 4)
    with weights w (n,), in x's coordinates (3, 3), float64."""
    x, w = x.double(), w.double()
    T0, T1 = _hartley(x[:, :2], w), _hartley(x[:, 2:], w)
    y = torch.cat([_apply(T0, x[:, :2]), _apply(T1, x[:, 2:])], 1)[None]
    if homography:
        return torch.linalg.inv(T1) @ weighted_dlt_homography(y, w[None])[0] @ T0
    return project_to_essential((T1.T @ weighted_eight_point(y, w[None])[0] @ T0)[None])[0]


IRLS_ITERS = 20  # at most; the kernel halves from the start's residual scale to the threshold, then 3 rounds there
IRLS_FINAL = 3


def irls_refine(x: torch.Tensor, w: torch.Tensor, model: torch.Tensor, threshold: float,
                homography: bool = False) -> torch.Tensor:
    """Deterministic refinement of a model without sampling: iteratively reweighted least squares.

    x (n, 4) correspondences, w (n,) >= 0 prior weights (the network's inlier probabilities), model (3, 3) the
    start (E in normalised coordinates, or H), threshold the inlier threshold (Sampson distance, or transfer error,
    in x's units). Each round solves the Hartley-normalised weighted eight-point (or DLT) with weights
    w_i / (1 + r_i^2 / c^2) (Cauchy) on the current residuals r_i; the kernel width c starts at the prior-weighted
    median residual and halves each round down to `threshold`. E is projected to singular values (1, 1, 0).
    Runs in float64. Returns the refined (3, 3) model.
    """
    x, w, M = x.double(), w.double().clamp_min(0), model.double()
    residual = _transfer if homography else _sampson
    r2 = residual(x, M)
    finite = torch.isfinite(r2)
    if int((w[finite] > 0).sum()) < 8:
        return M
    order = torch.argsort(r2[finite])
    cum = torch.cumsum(w[finite][order], 0)
    c = float(r2[finite][order][int(torch.searchsorted(cum, cum[-1] / 2).clamp_max(len(cum) - 1))]) ** 0.5
    c, final = max(c, threshold), 0
    for _ in range(IRLS_ITERS):
        wi = torch.where(torch.isfinite(r2), w / (1.0 + r2 / c**2), torch.zeros_like(w))
        M_new = normalised_fit(x, wi, homography)
        if not bool(torch.isfinite(M_new).all()):
            break
        M = M_new / M_new.norm()
        r2 = residual(x, M)
        final += c <= threshold
        if final >= IRLS_FINAL:
            break
        c = max(threshold, c / 2)
    return M
