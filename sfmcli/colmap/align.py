"""Alignment of a model to ground-truth cameras (a similarity), and its errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sfmcli.datasets.cameras import Camera


def align_to_gt(rec, gt: dict[str, Camera]) -> dict | None:
    """Align a reconstruction to GT cameras by a similarity on camera centres (Umeyama, pycolmap's
    estimate_sim3d) and report per-image errors: rotation (degrees), rotation once the rotation shared by
    all cameras in their own frame is removed (a calibration bias such as a principal point off the GT one
    shows up there as "common_rotation_offset_deg"), the relative rotation of every pair of cameras (free of
    the alignment), and camera centre (GT units). Images are matched by
    name, or by base name. None when fewer than 3 images are in common."""
    import pycolmap

    from sfmcli.geometry import angle_error_R

    by_base = {Path(n).name: c for n, c in gt.items()}
    est, ref, names = [], [], []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        cam = gt.get(image.name) or by_base.get(Path(image.name).name)
        if cam is not None:
            est.append(image)
            ref.append(cam)
            names.append(image.name)
    if len(est) < 3:
        return None
    src = np.array([im.projection_center() for im in est], np.float64)
    tgt = np.array([c.center for c in ref], np.float64)
    sim = pycolmap.estimate_sim3d(src, tgt)
    if sim is None:
        return None
    R_sim = np.asarray(sim.rotation.matrix())
    aligned = (sim.scale * (R_sim @ src.T)).T + np.asarray(sim.translation).reshape(1, 3)
    centre_err = np.linalg.norm(aligned - tgt, axis=1)
    R_est = [np.asarray(im.cam_from_world().rotation.matrix()) @ R_sim.T for im in est]
    rot_err = np.array([angle_error_R(c.R, R) for c, R in zip(ref, R_est, strict=True)])
    # the rotation all cameras share in their own frame (R_est = R_off R_gt), e.g. from a principal point
    # that differs from GT; its chordal mean is removed for the second rotation error
    U, _, Vt = np.linalg.svd(sum(R @ c.R.T for c, R in zip(ref, R_est, strict=True)))
    R_off = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    rot_err_unbiased = np.array([angle_error_R(c.R, R_off.T @ R) for c, R in zip(ref, R_est, strict=True)])
    scene_size = float(np.median(np.linalg.norm(tgt - tgt.mean(axis=0), axis=1)))
    # gauge-free: the relative rotation of every pair of aligned cameras against the ground truth's
    rel_err = np.array([angle_error_R(ref[j].R @ ref[i].R.T, R_est[j] @ R_est[i].T)
                        for i in range(len(est)) for j in range(i + 1, len(est))])

    def summary(x: np.ndarray) -> dict:
        return {"median": float(np.median(x)), "mean": float(np.mean(x)), "max": float(np.max(x))}

    return {"num_aligned": len(est), "rotation_error_deg": summary(rot_err),
            "rotation_error_offset_removed_deg": summary(rot_err_unbiased),
            "relative_rotation_error_deg": summary(rel_err),
            "common_rotation_offset_deg": angle_error_R(np.eye(3), R_off), "center_error": summary(centre_err),
            "scene_radius": scene_size, "per_image": {n: {"rotation_deg": float(r), "center": float(c)}
                                                      for n, r, c in zip(names, rot_err, centre_err, strict=True)}}
