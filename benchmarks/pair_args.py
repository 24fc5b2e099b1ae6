"""Command-line arguments shared by the benchmark scripts that read real pairs with ground truth: --pairs
(pairs_with_gt.txt) or --cameras (cameras.txt, every pair within --min-gap), --images, --ratio and
--max-keypoints."""

from __future__ import annotations

import argparse
from pathlib import Path

from sfmcli.datasets.cameras import pairs_from_cameras, read_cameras
from sfmcli.datasets.pairs import PairGT, read_pairs


def add_pair_args(parser: argparse.ArgumentParser, ratio: float) -> None:
    """Add the shared arguments, with `ratio` as the default ratio test."""
    parser.add_argument("--pairs")
    parser.add_argument("--cameras")
    parser.add_argument("--images")
    parser.add_argument("--min-gap", type=int, default=1)
    parser.add_argument("--ratio", type=float, default=ratio)
    parser.add_argument("--max-keypoints", type=int, default=2000)


def load_pairs(parser: argparse.ArgumentParser, args: argparse.Namespace) -> tuple[list[PairGT], Path]:
    """The pairs the arguments name and their image folder (images/ beside the file unless --images)."""
    if not (args.pairs or args.cameras):
        parser.error("give --pairs or --cameras")
    source = Path(args.pairs or args.cameras)
    pairs = read_pairs(source) if args.pairs else pairs_from_cameras(read_cameras(source), args.min_gap)
    return pairs, Path(args.images) if args.images else source.parent / "images"
