"""SFMambaNet configuration: the paper's hyperparameters (Section III-F) as defaults, and the ablation variants
of its component table (Table "Ablation study of the main components")."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from sfmcli.errors import InputError


@dataclass
class SFMambaConfig:
    """Architecture of one SFMambaNet. Every number the paper gives is the default here."""

    dim: int = 128  # D, channel dimension
    fourier_dim: int = 64  # d_f, rows of the Gaussian projection B in SGEA
    # Vague in the paper: std of B. Normalised coordinates are O(1), so sigma = 1 puts 2*pi*B*dC at O(1) phases.
    fourier_sigma: float = 1.0
    num_clusters: int = 256  # m, DiffPool clusters in SSCM
    knn: int = 18  # k, neighbours of the local graph
    d_state_lsga: int = 8  # SSM state size of the Mamba blocks in LSGA (BiMamba, BiCSM)
    d_state_sigm: int = 16  # SSM state size of the Mamba blocks in SIGM
    d_conv: int = 4  # Mamba defaults (Gu & Dao): causal conv width and expansion
    expand: int = 2
    # Vague in the paper: "a sequence of ResNet blocks" in LGC; two keep the model near its 2.01 M parameters.
    resnet_blocks: int = 2
    # Vague: the learnable gate's native length; it is interpolated to each sequence's rfft length.
    gate_freqs: int = 129
    num_stages: int = 2  # two cascaded pruning blocks
    prune_ratio: float = 0.5  # each stage keeps this fraction of its input (CLNet's sampling rate)
    side_channels: int = 0  # extra per-correspondence inputs (e.g. ratio-test value); the paper uses none
    verify_threshold: float = 1e-4  # full-size verification: symmetric epipolar distance (normalised coords)
    # Components (the ablation switches). Baseline = the two-stage frame with none of them.
    use_lsga: bool = True  # SGEA + SSCM after LGC
    use_sigm: bool = True  # spectral-integrated global Mamba
    use_mamba: bool = False  # a plain unidirectional Mamba global aggregator (the paper's "Mamba" row)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> SFMambaConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise InputError(f"unknown SFMambaNet config keys: {', '.join(unknown)}")
        return cls(**data)


# One entry per row of the paper's component ablation; "full" (Baseline + SIGM + LSGA) is the final model.
VARIANTS: dict[str, dict] = {
    "baseline": dict(use_lsga=False, use_sigm=False, use_mamba=False),
    "mamba": dict(use_lsga=False, use_sigm=False, use_mamba=True),
    "sigm": dict(use_lsga=False, use_sigm=True, use_mamba=False),
    "lsga": dict(use_lsga=True, use_sigm=False, use_mamba=False),
    "mamba+lsga": dict(use_lsga=True, use_sigm=False, use_mamba=True),
    "full": dict(use_lsga=True, use_sigm=True, use_mamba=False),
    "all": dict(use_lsga=True, use_sigm=True, use_mamba=True),
}


def variant_config(name: str, **overrides) -> SFMambaConfig:
    """The config of ablation variant `name` (see VARIANTS), with optional field overrides."""
    if name not in VARIANTS:
        raise InputError(f"unknown model variant {name!r}; choose from {', '.join(VARIANTS)}")
    return SFMambaConfig(**{**VARIANTS[name], **overrides})


__all__ = ["SFMambaConfig", "VARIANTS", "variant_config"]
