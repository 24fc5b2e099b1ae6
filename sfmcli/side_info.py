"""Side information per match: what SIFT gives besides the two locations, as extra input channels of SFMambaNet
(our extension; the paper's network sees coordinates only).

Names, in channel order: "ratio" the ratio-test value (1 channel); "angle" the keypoints' orientation change,
image 1 less image 0, as (cos, sin) (2 channels); "scale" the log of their size ratio, image 1 over image 0
(1 channel). A true match's angle and scale agree with its neighbours' (the local rotation and zoom between the
views); an outlier's are random.
"""

from __future__ import annotations

import numpy as np

from sfmcli.errors import InputError

SIDE_INFO = {"ratio": 1, "angle": 2, "scale": 1}  # name -> channels


def parse_side_info(text: str) -> tuple[str, ...]:
    """"ratio,angle,scale" -> the names in channel order (SIDE_INFO's), InputError on an unknown one."""
    names = {n.strip() for n in text.split(",") if n.strip()}
    unknown = sorted(names - set(SIDE_INFO))
    if unknown:
        raise InputError(f"unknown side information {', '.join(unknown)}; choose from {', '.join(SIDE_INFO)}")
    return tuple(n for n in SIDE_INFO if n in names)


def side_channels(text: str) -> int:
    """The number of input channels of the side information `text` (comma-separated names)."""
    return sum(SIDE_INFO[n] for n in parse_side_info(text))


def keypoint_changes(angles0: np.ndarray, sizes0: np.ndarray, angles1: np.ndarray, sizes1: np.ndarray,
                     idx0: np.ndarray, idx1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The orientation change (degrees in [-180, 180), image 1 less image 0) and log size ratio (image 1 over
    image 0) of the matches idx0 <-> idx1 (M,) between keypoints with OpenCV angles (degrees) and sizes.
    Returns two (M,) float32 arrays."""
    a0, a1 = np.asarray(angles0, np.float64)[idx0], np.asarray(angles1, np.float64)[idx1]
    s0, s1 = np.asarray(sizes0, np.float64)[idx0], np.asarray(sizes1, np.float64)[idx1]
    angle = (a1 - a0 + 180.0) % 360.0 - 180.0
    return angle.astype(np.float32), np.log(np.maximum(s1, 1e-6) / np.maximum(s0, 1e-6)).astype(np.float32)


def side_features(text: str, ratios: np.ndarray, angles: np.ndarray | None,
                  log_scales: np.ndarray | None) -> np.ndarray | None:
    """The network's side input (M, channels) float32 for the names in `text` from per-match ratio-test values,
    orientation changes (degrees) and log size ratios (M,); None when `text` names nothing. InputError when a
    name needs an array that is None (matches without keypoint orientations and sizes)."""
    names = parse_side_info(text)
    if not names:
        return None
    cols = []
    for name in names:
        if name == "ratio":
            cols.append(np.asarray(ratios, np.float64).reshape(-1, 1))
            continue
        values = angles if name == "angle" else log_scales
        if values is None:
            raise InputError(f"these weights need the keypoints' {name} per match (SIFT orientations and sizes)")
        values = np.asarray(values, np.float64).reshape(-1)
        cols.append(np.stack([np.cos(np.deg2rad(values)), np.sin(np.deg2rad(values))], 1) if name == "angle"
                    else values[:, None])
    return np.concatenate(cols, 1).astype(np.float32)


def item_side_features(text: str, item: dict) -> np.ndarray | None:
    """`side_features` of one pair read by `OANetH5` (its "ratios", "angles" and "log_scales")."""
    return side_features(text, item["ratios"], item["angles"], item["log_scales"])


__all__ = ["SIDE_INFO", "item_side_features", "keypoint_changes", "parse_side_info", "side_channels",
           "side_features"]
