"""Synthetic data: rendered piecewise-planar scenes with known cameras, HPatches-style homography sets
and OANet-layout training pairs."""
