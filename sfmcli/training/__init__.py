"""Training SFMambaNet: the paper's losses and schedule, checkpoints, validation, DDP."""
