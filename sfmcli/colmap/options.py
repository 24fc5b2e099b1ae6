"""Settings of `sfmcli colmap` (ColmapOptions), its choices and constants, and COLMAP's log level."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

from sfmcli import retrieval
from sfmcli.errors import InputError

CAMERA_MODES = ("exif", "single", "per-folder", "per-image")
CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
MAPPERS = ("incremental", "global")
MAP_ATTEMPTS = 3  # incremental mapping runs at most (see reconstruct)
VERIFIERS = ("ours", "colmap")
GEOMETRY_CHOICES = ("auto", "essential", "fundamental")
MIN_NUM_INLIERS = 15  # COLMAP's TwoViewGeometryOptions.min_num_inliers: fewer = no verified geometry
MIN_PARTNERS = 3  # verified partners in a model that make an image left out of it worth another mapping run
MIN_MODEL_SIZE = 3  # models of fewer images are dropped (COLMAP: 10, which loses the small scenes of a mixed folder)
WORKSPACE = ".sfmcli"  # inside the output folder: feature cache, pair journal, temporary models

Log = Callable[[str], None]


@dataclass
class ColmapOptions:
    """Settings of `run_colmap` beyond the two-view MatchConfig (see `sfmcli colmap --help`)."""

    pairs: str = "exhaustive"
    camera_mode: str = "exif"
    camera_model: str = "SIMPLE_RADIAL"
    mapper: str = "incremental"
    verify: str = "ours"
    geometry: str = "auto"
    reconstruct: bool = True
    export_txt: bool = False
    export_ply: bool = False
    overwrite: bool = False
    resume: bool = False
    recursive: bool = False
    workers: int | None = 1  # None: batch.auto_workers
    cache_dir: str | None = None
    gt_cameras: str | None = None
    map_attempts: int = MAP_ATTEMPTS
    map_seed: int = 0
    map_threads: int = 1  # incremental mapper threads (0: all cores); one makes mapping repeatable
    max_pairs: int | None = None  # test hook: stop (as if killed) after this many newly matched pairs
    verbose: bool = False  # COLMAP's own log lines on stderr (else only its fatal errors)
    matches: str | None = None  # match-pairs --colmap output: the database from it, no matching here

    def validate(self) -> None:
        """InputError naming the option for an unknown choice."""
        for option, value, choices in (("--camera-mode", self.camera_mode, CAMERA_MODES),
                                       ("--camera-model", self.camera_model, CAMERA_MODELS),
                                       ("--mapper", self.mapper, MAPPERS), ("--verify", self.verify, VERIFIERS),
                                       ("--geometry", self.geometry, GEOMETRY_CHOICES)):
            if value not in choices:
                raise InputError(f"{option} must be one of {', '.join(choices)}, got {value!r}")
        if self.map_threads < 0:
            raise InputError(f"--map-threads must be 0 (all cores) or more, got {self.map_threads}")
        if self.map_attempts < 1:
            raise InputError(f"--map-attempts must be at least 1, got {self.map_attempts}")
        if self.overwrite and self.resume:
            raise InputError("--overwrite and --resume exclude each other")
        retrieval.check_spec(self.pairs)  # InputError for a --pairs part that is no pairing and no file


def colmap_log(verbose: bool) -> None:
    """Show COLMAP's (glog's) log lines from INFO up when `verbose`, else only fatal ones, in this process and in the
    worker processes it starts (through GLOG_minloglevel, which they read in `worker_log`)."""
    os.environ["GLOG_minloglevel"] = "0" if verbose else "3"
    worker_log()


def worker_log() -> None:
    """COLMAP's log level from GLOG_minloglevel (set by `colmap_log`; fatal only when unset)."""
    import pycolmap

    pycolmap.logging.minloglevel = int(os.environ.get("GLOG_minloglevel", "3"))
