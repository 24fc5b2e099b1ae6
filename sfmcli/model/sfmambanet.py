"""SFMambaNet (Section III): two cascaded pruning blocks, the weighted eight-point algorithm and full-size
verification.

    (W1, C1) = f1(C),  (W2, C2) = f2(W1, C1),  E = g(W2, C2),  D = h(E, C)

Input dict: "x" (B, N, 4) normalised correspondences [u0, v0, u1, v1]; optional "side" (B, N, side_channels).
Output dict:
    "logits": [(B, N), (B, N1)] per-stage inlier logits on each stage's input,
    "indices": [(B, N1), (B, N2)] indices into the N inputs of what each stage keeps,
    "E": (B, 3, 3) weighted eight-point estimate from the second stage's kept set,
    "residual": (B, N) symmetric epipolar distance of all N inputs under E,
    "verified": (B, N) bool, residual < verify_threshold (the full-size verification),
    "prob": (B, N) inlier probability of every input (the deepest stage that saw it decides).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from sfmcli.model.config import SFMambaConfig
from sfmcli.model.eight_point import symmetric_epipolar_distance, weighted_eight_point
from sfmcli.model.layers import Float32Linear, PointCN, gather_points
from sfmcli.model.lgc import LGC
from sfmcli.model.lsga import LSGA
from sfmcli.model.sigm import SIGM
from sfmcli.model.ssm import MambaLayer


class GlobalMamba(nn.Module):
    """The ablation's plain unidirectional Mamba aggregator: as many Mamba layers as SIGM has (two), each
    pre-norm with a residual. (B, N, D) -> (B, N, D)."""

    def __init__(self, dim: int, d_state: int, d_conv: int, expand: int, layers: int = 2):
        super().__init__()
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(layers))
        self.layers = nn.ModuleList(MambaLayer(dim, d_state, d_conv, expand) for _ in range(layers))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for norm, layer in zip(self.norms, self.layers, strict=True):
            x = x + layer(norm(x))
        return x


class PruningBlock(nn.Module):
    """One pruning stage: LSGFE (LGC + LSGA) and SGCA (SIGM), then a per-correspondence logit.

    x (B, n, c_in) -> logits (B, n); the features before the head are kept for diagnostics.
    """

    def __init__(self, cfg: SFMambaConfig, c_in: int):
        super().__init__()
        d = cfg.dim
        self.lgc = LGC(c_in, d, cfg.knn, cfg.resnet_blocks)
        self.lsga = (LSGA(d, cfg.fourier_dim, cfg.fourier_sigma, cfg.num_clusters, cfg.d_state_lsga, cfg.d_conv,
                          cfg.expand, cfg.cluster_order) if cfg.use_lsga else None)
        self.sigm = SIGM(d, cfg.d_state_sigm, cfg.d_conv, cfg.expand, cfg.gate_freqs) if cfg.use_sigm else None
        self.mamba = GlobalMamba(d, cfg.d_state_sigm, cfg.d_conv, cfg.expand) if cfg.use_mamba else None
        # Vague in the paper: the prediction head. Two ResNet blocks then a linear logit, as in CLNet.
        self.head = nn.Sequential(PointCN(d), PointCN(d))
        # fp32 logits: bf16 would round them to 8 bits and tie the stage's top-k choice at its threshold
        self.logit = Float32Linear(d, 1)

    def forward(self, x: torch.Tensor, coords: torch.Tensor, diagnostics: dict | None = None) -> torch.Tensor:
        """x (B, n, c_in) network input, coords (B, n, 4) its correspondences -> logits (B, n)."""
        f, idx = self.lgc(x)
        perm = None
        if self.lsga is not None:
            f, perm = self.lsga(f, coords, idx)
        if self.sigm is not None:
            if diagnostics is not None:
                f, before, after = self.sigm(f, perm, return_ordered=True)
                diagnostics.setdefault("sigm", []).append({"before": before, "after": after, "perm": perm})
            else:
                f = self.sigm(f, perm)
        if self.mamba is not None:
            f = self.mamba(f)
        return self.logit(self.head(f)).squeeze(-1)


def keep_count(n: int, ratio: float, minimum: int = 16) -> int:
    """How many of n correspondences a stage keeps: ceil(n * ratio), but never fewer than min(n, minimum)."""
    return max(math.ceil(n * ratio), min(n, minimum))


def logits_to_weights(logits: torch.Tensor) -> torch.Tensor:
    """Eight-point weights from logits, relu(tanh(.)) as in OANet/CLNet."""
    return torch.relu(torch.tanh(logits))


class SFMambaNet(nn.Module):
    """The full network; see the module docstring for the dict in and out."""

    def __init__(self, cfg: SFMambaConfig | None = None):
        super().__init__()
        self.cfg = cfg or SFMambaConfig()
        c0 = 4 + self.cfg.side_channels
        # stages after the first also receive the previous stage's weights (one more channel)
        self.stages = nn.ModuleList(PruningBlock(self.cfg, c0 + (k > 0)) for k in range(self.cfg.num_stages))

    def forward(self, data: dict, diagnostics: dict | None = None) -> dict:
        x = data["x"]
        side = data.get("side")
        batch, n = x.shape[:2]
        idx = torch.arange(n, device=x.device).expand(batch, n)  # indices into the N inputs
        coords, feats = x, x if side is None else torch.cat([x, side], -1)
        prob = torch.zeros(batch, n, device=x.device, dtype=x.dtype)
        logits_all, indices_all = [], []
        weights = prev = None
        for stage in self.stages:
            inp = feats if prev is None else torch.cat([feats, prev[..., None]], -1)
            logits = stage(inp, coords, diagnostics)
            logits_all.append(logits)
            prob = prob.scatter(1, idx, torch.sigmoid(logits))
            keep = logits.topk(keep_count(logits.shape[1], self.cfg.prune_ratio), dim=1).indices
            idx, coords, feats = gather_points(idx, keep), gather_points(coords, keep), gather_points(feats, keep)
            weights = logits_to_weights(gather_points(logits, keep))
            indices_all.append(idx)
            prev = weights.detach() if self.cfg.detach_weights else weights  # stage k+1's extra input channel
        E = weighted_eight_point(coords, weights)
        residual = symmetric_epipolar_distance(x, E)
        return {"logits": logits_all, "indices": indices_all, "E": E, "weights": weights, "residual": residual,
                "verified": residual < self.cfg.verify_threshold, "prob": prob}
