"""Reconstruct a collection with COLMAP's own pipeline and a known pinhole camera, held fixed, for collections
whose camera COLMAP cannot determine from the photos (forward motion, a narrow field of view, no EXIF).

    python -m benchmarks.training.reconstruct_known_camera ../shared/data/train_photos/kitti
        --work data/recon_known/kitti [--camera kitti-odometry-00]

pycolmap SIFT with one shared PINHOLE camera of the given intrinsics, exhaustive matching with COLMAP's
verification, incremental mapping with the focal length and principal point left out of bundle adjustment.
Models go to WORK/sparse/<k>; the summary (registered images, points, reprojection error, per-frame step
length and rotation) is printed. `pairs_from_model.py WORK/sparse/0 ...` then writes validation pairs.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np

from sfmcli.geometry import rotation_angle

# fx, fy, cx, cy with pixel centres at integers. KITTI odometry sequences 00-02 (rectified 1241 x 376 frames,
# the size of train_photos/kitti) share this calibration in their public calib.txt (P0 and P2).
CAMERAS = {"kitti-odometry-00": (1241, 376, (718.856, 718.856, 607.1928, 185.2157))}


def main(argv: list[str] | None = None) -> int:
    import pycolmap

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("images")
    parser.add_argument("--work", required=True, help="Output folder (replaced).")
    parser.add_argument("--camera", default="kitti-odometry-00", choices=sorted(CAMERAS))
    args = parser.parse_args(argv)
    width, height, (fx, fy, cx, cy) = CAMERAS[args.camera]
    work = Path(args.work)
    shutil.rmtree(work, ignore_errors=True)
    (work / "sparse").mkdir(parents=True)
    db = work / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = f"{fx},{fy},{cx + 0.5},{cy + 0.5}"  # COLMAP's pixel centres are at +0.5
    pycolmap.extract_features(db, args.images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              device=pycolmap.Device.cpu)
    with pycolmap.Database.open(db) as d:
        sizes = {(c.width, c.height) for c in d.read_all_cameras()}
    if sizes != {(width, height)}:
        parser.error(f"--camera {args.camera} is for {width} x {height} images, these are {sorted(sizes)}")
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    options = pycolmap.IncrementalPipelineOptions()
    options.ba_refine_focal_length = options.ba_refine_principal_point = options.ba_refine_extra_params = False
    models = pycolmap.incremental_mapping(db, args.images, work / "sparse", options=options)
    for k, rec in sorted(models.items()):
        ims = sorted(rec.images.values(), key=lambda im: im.name)
        centres = np.array([im.projection_center() for im in ims])
        rotations = [im.cam_from_world().rotation.matrix() for im in ims]
        steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
        turns = [rotation_angle(b @ a.T) for a, b in zip(rotations[:-1], rotations[1:], strict=True)]
        print(f"model {k}: {rec.num_reg_images()} images, {rec.num_points3D()} points, reprojection error "
              f"{rec.compute_mean_reprojection_error():.3f} px; consecutive frames: step {steps.min():.3f}-"
              f"{steps.max():.3f}, rotation {min(turns):.2f}-{max(turns):.2f} deg")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
