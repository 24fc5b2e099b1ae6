"""SFMambaNet: one module per block of the paper (LGC, LSGA = SGEA + SSCM, SIGM), the selective scan, the
weighted eight-point algorithm, and the two-stage network that joins them. `SFMambaNet` is imported on first use,
so that the configs load without torch (`sfmcli --help` never imports it)."""

from sfmcli.model.config import VARIANTS, SFMambaConfig, variant_config

__all__ = ["SFMambaConfig", "SFMambaNet", "VARIANTS", "variant_config"]


def __getattr__(name: str):
    if name == "SFMambaNet":
        from sfmcli.model.sfmambanet import SFMambaNet

        return SFMambaNet
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
