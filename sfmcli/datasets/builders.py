"""What the two builders of OANet-layout training files (`synth dataset` from renders, `dataset from-model`
from COLMAP models) share: the inlier threshold on the labels and the set-up of their worker processes. The
files themselves are written with `sfmcli.datasets.oanet_h5.OANetH5Writer`."""

from __future__ import annotations

import signal

INLIER_THRESHOLD = 1e-4  # ys (squared symmetric epipolar distance) below this count as inliers (OANet's convention)


def init_worker() -> None:
    """Pool worker setup: one OpenCV thread per process, Ctrl-C handled by the parent only, plain SIGTERM."""
    import cv2

    cv2.setNumThreads(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
