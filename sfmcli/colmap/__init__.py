"""COLMAP export and reconstruction: our SIFT + SFMambaNet two-view geometry in a pycolmap database, then
pycolmap's mappers; COLMAP's own pipeline on the same images for comparison; alignment to GT cameras.

One module per step, each importing only those before it: `options` (settings, choices, COLMAP's log),
`cameras` (which images share a camera), `database` (verified geometries, writing and reading the database),
`mapping` (mapping with retries, the scenes of a mixed folder, model statistics), `align` (to ground-truth
cameras), `run` (`run_colmap`, the whole command) and `reference` (COLMAP's own pipeline). The names below are
the public ones.
"""

from sfmcli.colmap.align import align_to_gt
from sfmcli.colmap.cameras import CameraSpec, assign_cameras, colmap_camera, pair_geometry
from sfmcli.colmap.database import database_contents, two_view_geometry, write_database
from sfmcli.colmap.mapping import (
    connected_images,
    export_models,
    image_root,
    load_models,
    model_stats,
    reconstruct,
    verified_components,
    verified_pairs,
)
from sfmcli.colmap.options import (
    CAMERA_MODELS,
    CAMERA_MODES,
    GEOMETRY_CHOICES,
    MAP_ATTEMPTS,
    MAPPERS,
    MIN_MODEL_SIZE,
    MIN_NUM_INLIERS,
    VERIFIERS,
    WORKSPACE,
    ColmapOptions,
    colmap_log,
)
from sfmcli.colmap.reference import run_reference
from sfmcli.colmap.run import no_model_reason, run_colmap

__all__ = [
    "CAMERA_MODELS", "CAMERA_MODES", "GEOMETRY_CHOICES", "MAPPERS", "MAP_ATTEMPTS", "MIN_MODEL_SIZE",
    "MIN_NUM_INLIERS", "VERIFIERS", "WORKSPACE", "CameraSpec", "ColmapOptions", "align_to_gt", "assign_cameras",
    "colmap_camera", "colmap_log", "connected_images", "database_contents", "export_models", "image_root",
    "load_models", "model_stats", "no_model_reason", "pair_geometry", "reconstruct", "run_colmap", "run_reference",
    "two_view_geometry", "verified_components", "verified_pairs", "write_database",
]
