"""Spectral-Integrated Global Mamba (SIGM) block, Section III-D.

On the cluster-ordered sequence F^GL_ord = Pi(F^GL) (B, N, D): a forward Mamba, FFT along the sequence, a
learnable complex gate W1 interpolated to the current length, IFFT (F^S_fwd); flip, a second Mamba, gate W2
(F^S_bwd); F^O = Pi^-1(LayerNorm(F^GL_ord + F^S_fwd + Flip(F^S_bwd))).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from sfmcli.model.lsga import permute, unpermute
from sfmcli.model.ssm import MambaLayer


class FrequencyGate(nn.Module):
    """Global-filter gate (GFNet): x (B, L, D) -> IFFT(FFT(x) * Interp(W)), W complex (gate_freqs, D)."""

    def __init__(self, dim: int, gate_freqs: int):
        super().__init__()
        weight = torch.zeros(gate_freqs, dim, 2)
        weight[..., 0] = 1.0  # identity filter at initialisation: training starts from the plain scan
        self.weight = nn.Parameter(weight)

    def gate(self, n_freq: int) -> torch.Tensor:
        """The complex gate linearly interpolated to n_freq frequencies, (n_freq, D)."""
        w = self.weight
        if w.shape[0] != n_freq:
            w = F.interpolate(w.permute(2, 1, 0), size=n_freq, mode="linear", align_corners=True).permute(2, 1, 0)
        return torch.view_as_complex(w.contiguous())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        length = x.shape[1]
        spec = torch.fft.rfft(x.float(), dim=1, norm="ortho")
        return torch.fft.irfft(spec * self.gate(spec.shape[1]), n=length, dim=1, norm="ortho").to(x.dtype)


class SIGM(nn.Module):
    """Forward spectral scan, then a backward spectral scan that absorbs it. (F^GL, Pi) -> F^O, all (B, N, D)."""

    def __init__(self, dim: int, d_state: int, d_conv: int, expand: int, gate_freqs: int):
        super().__init__()
        self.mamba_fwd = MambaLayer(dim, d_state, d_conv, expand)
        self.mamba_bwd = MambaLayer(dim, d_state, d_conv, expand)
        self.gate_fwd = FrequencyGate(dim, gate_freqs)
        self.gate_bwd = FrequencyGate(dim, gate_freqs)
        self.norm = nn.LayerNorm(dim)

    def forward(self, f_gl: torch.Tensor, perm: torch.Tensor | None = None,
                return_ordered: bool = False):
        """f_gl (B, N, D), perm (B, N) or None (input order) -> F^O (B, N, D).

        With return_ordered, also returns (F^GL_ord, LayerNorm output before Pi^-1) for the frequency diagnostic.
        """
        x = f_gl if perm is None else permute(f_gl, perm)
        f_fwd = self.gate_fwd(self.mamba_fwd(x))
        f_bwd = self.gate_bwd(self.mamba_bwd(f_fwd.flip(1)))
        y = self.norm(x + f_fwd + f_bwd.flip(1))
        out = y if perm is None else unpermute(y, perm)
        return (out, x, y) if return_ordered else out
