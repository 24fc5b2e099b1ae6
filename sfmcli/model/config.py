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
    # Vague in the paper: "a sequence of ResNet blocks" in LGC; two give 2.35 M parameters with the sizes above
    # (the paper reports 2.01 M; its head and block internals are unstated, so the gap is not attributable).
    resnet_blocks: int = 2
    # Vague: the learnable gate's native length; it is interpolated to each sequence's rfft length.
    gate_freqs: int = 129
    num_stages: int = 2  # two cascaded pruning blocks
    prune_ratio: float = 0.5  # each stage keeps this fraction of its input (CLNet's sampling rate)
    side_channels: int = 0  # extra per-correspondence inputs (e.g. ratio-test value); the paper uses none
    # Which side information those channels carry (`sfmcli.side_info`, e.g. "ratio,angle,scale"); our extension.
    side_info: str = ""
    # Full-size verification: III-A names the Sampson distance, III-F a symmetric epipolar distance below 1e-4;
    # the latter is used (the labels' own distance, so verified sets and labels are comparable; see the model card).
    verify_threshold: float = 1e-4
    # Vague: whether stage 2's input weights carry gradients into stage 1. Detached, as CLNet and MS2DGNet do, so
    # each stage's loss trains its own stage (settled on the validation split; see the model card).
    detach_weights: bool = True
    # The scan order of SSCM: "assignment" sorts points by the cluster whose pooling weight (softmax over the N
    # points, DiffPool's assignment) is largest; "logits" by the argmax of the raw logits over the m clusters,
    # which occupied only 5-9 of 256 slots on real pairs (see the model card).
    cluster_order: str = "assignment"
    # Components (the ablation switches). Baseline = the two-stage frame with none of them.
    use_lsga: bool = True  # SGEA + SSCM after LGC
    use_sigm: bool = True  # spectral-integrated global Mamba
    use_mamba: bool = False  # a plain unidirectional Mamba global aggregator (the paper's "Mamba" row)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def architecture(self) -> dict:
        """The fields that shape the parameters (weights transfer between configs equal in these)."""
        return {k: v for k, v in self.to_dict().items() if k not in BEHAVIOUR_FIELDS}

    @classmethod
    def from_dict(cls, data: dict) -> SFMambaConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        # checkpoints from before these options existed were trained with the logits order and attached weights
        data = {"cluster_order": "logits", "detach_weights": False, **data}
        unknown = sorted(set(data) - names)
        if unknown:
            raise InputError(f"unknown SFMambaNet config keys: {', '.join(unknown)}")
        if data.get("side_channels") == 1 and "side_info" not in data:  # before side_info: the ratio alone
            data["side_info"] = "ratio"
        return cls(**data)


# Fields that change what the network computes or trains but not its parameters.
BEHAVIOUR_FIELDS = ("verify_threshold", "detach_weights", "cluster_order", "side_info")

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
    """The config of ablation variant `name` (see VARIANTS), with optional field overrides; a `side_info` override
    sets side_channels to its channel count."""
    from sfmcli.side_info import parse_side_info, side_channels

    if name not in VARIANTS:
        raise InputError(f"unknown model variant {name!r}; choose from {', '.join(VARIANTS)}")
    if overrides.get("side_info"):
        overrides = {**overrides, "side_info": ",".join(parse_side_info(overrides["side_info"])),
                     "side_channels": side_channels(overrides["side_info"])}
    return SFMambaConfig(**{**VARIANTS[name], **overrides})


__all__ = ["SFMambaConfig", "VARIANTS", "variant_config"]
