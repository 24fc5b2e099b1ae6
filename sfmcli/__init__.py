"""sfmcli: two-view matching with SFMambaNet, a learned correspondence pruner."""

__version__ = "0.2.0"
