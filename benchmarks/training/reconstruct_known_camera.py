"""Reconstruct a collection with COLMAP's own pipeline and a known pinhole camera, held fixed, for collections
whose camera COLMAP cannot determine from the photos (forward motion, a narrow field of view, no EXIF); with
known poses too (KITTI's ground truth), only the 3D points are triangulated.

    python -m benchmarks.training.reconstruct_known_camera ../shared/data/train_photos/kitti
        --work data/recon/kitti.known [--camera kitti-odometry-00]
    python -m benchmarks.training.reconstruct_known_camera ../shared/data/train_photos/kitti_seq1
        --work data/recon/kitti_seq1.known --kitti-calib calib.txt --kitti-poses poses.txt

pycolmap SIFT with one shared PINHOLE camera of the given intrinsics, exhaustive matching with COLMAP's
verification, then either incremental mapping with the focal length and principal point left out of bundle
adjustment, or (`--kitti-poses`) COLMAP's point triangulator at the given camera-to-world poses (one 3 x 4 matrix
a line, one line a photo in name order, KITTI odometry's `poses.txt`), which leaves every pose as given. Models
go to WORK/sparse/<k>; the summary (registered images, points, reprojection error, per-frame step length and
rotation) is printed. `pairs_from_model.py WORK/sparse/0 ...` then writes validation pairs.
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


def kitti_camera(calib: Path) -> tuple[float, float, float, float]:
    """fx, fy, cx, cy of the left grey camera (P0) of a KITTI odometry `calib.txt` (pixel centres at integers)."""
    p0 = np.array([v for v in calib.read_text().split() if not v.endswith(":")][:12], float).reshape(3, 4)
    return p0[0, 0], p0[1, 1], p0[0, 2], p0[1, 2]


def kitti_poses(path: Path) -> list[np.ndarray]:
    """Camera-to-world 4 x 4 poses of a KITTI odometry `poses.txt` (one 3 x 4 row-major matrix a line)."""
    rows = np.array(path.read_text().split(), float).reshape(-1, 12)
    return [np.vstack([r.reshape(3, 4), [0, 0, 0, 1]]) for r in rows]


def triangulate_at_poses(db: Path, images: str, out: Path, poses: list[np.ndarray]):
    """COLMAP's point triangulator at the given camera-to-world poses (images in name order); the model in `out`."""
    import pycolmap

    with pycolmap.Database.open(db) as d:
        cameras, ims = d.read_all_cameras(), sorted(d.read_all_images(), key=lambda im: im.name)
        keypoints = {im.image_id: d.read_keypoints(im.image_id)[:, :2] for im in ims}
    if len(ims) != len(poses):
        raise SystemExit(f"{len(poses)} poses for {len(ims)} photos")
    rec = pycolmap.Reconstruction()
    for cam in cameras:
        rec.add_camera_with_trivial_rig(cam)
    for im, world_from_cam in zip(ims, poses, strict=True):
        cam_from_world = np.linalg.inv(world_from_cam)
        image = pycolmap.Image(name=im.name, keypoints=keypoints[im.image_id].astype(np.float64),
                               camera_id=im.camera_id, image_id=im.image_id)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(cam_from_world[:3]))
    options = pycolmap.IncrementalPipelineOptions()
    options.ba_refine_focal_length = options.ba_refine_principal_point = options.ba_refine_extra_params = False
    out.mkdir(parents=True, exist_ok=True)
    return pycolmap.triangulate_points(rec, db, images, out, options=options)


def main(argv: list[str] | None = None) -> int:
    import pycolmap

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("images")
    parser.add_argument("--work", required=True, help="Output folder (replaced).")
    parser.add_argument("--camera", default="kitti-odometry-00", choices=sorted(CAMERAS))
    parser.add_argument("--kitti-calib", type=Path, help="KITTI odometry calib.txt: its P0 replaces --camera.")
    parser.add_argument("--kitti-poses", type=Path, help="KITTI odometry poses.txt: triangulate at these poses.")
    args = parser.parse_args(argv)
    width, height, (fx, fy, cx, cy) = CAMERAS[args.camera]
    if args.kitti_calib:
        width = height = None
        fx, fy, cx, cy = kitti_camera(args.kitti_calib)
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
    if width is not None and sizes != {(width, height)}:
        parser.error(f"--camera {args.camera} is for {width} x {height} images, these are {sorted(sizes)}")
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    if args.kitti_poses:
        models = {0: triangulate_at_poses(db, args.images, work / "sparse" / "0", kitti_poses(args.kitti_poses))}
    else:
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
