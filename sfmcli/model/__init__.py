"""SFMambaNet: one module per block of the paper (LGC, LSGA = SGEA + SSCM, SIGM), the selective scan, the
weighted eight-point algorithm, and the two-stage network that joins them."""

from sfmcli.model.config import VARIANTS, SFMambaConfig, variant_config
from sfmcli.model.sfmambanet import SFMambaNet

__all__ = ["SFMambaConfig", "SFMambaNet", "VARIANTS", "variant_config"]
