"""Tests for `sfmcli dataset from-model`: a rendered scene is reconstructed by COLMAP's own pipeline (the
intended path), pairs are built from that model, and their labels are checked against the renderer's exact
ones; determinism, resume, text models, workers, and the CLI's errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from sfmcli.batch import collect_images
from sfmcli.colmap import run_reference
from sfmcli.datasets.builders import INLIER_THRESHOLD
from sfmcli.datasets.cameras import read_cameras
from sfmcli.datasets.from_model import PairOptions, build_pairs_from_model, load_model, select_pairs
from sfmcli.datasets.oanet_h5 import OANetH5
from sfmcli.datasets.pairs import relative_pose
from sfmcli.errors import InputError
from sfmcli.features import extract_sift, load_image
from sfmcli.geometry import essential_from_pose, normalize_keypoints, pose_error, symmetric_epipolar_distance
from sfmcli.matching import match_nn
from sfmcli.synth.render import render_scene, write_scene

OPTIONS = PairOptions(min_covisible=20)
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> dict:
    """A rendered 6-view scene, its COLMAP reconstruction, and the pairs built from it."""
    root = tmp_path_factory.mktemp("from_model")
    write_scene(render_scene(3, 6, (640, 480), layout="outdoor", max_rotation_deg=30), root / "scene")
    images, _ = collect_images([root / "scene" / "images"])
    summary = run_reference(images, root / "colmap")
    assert summary["registered_images"] == 6
    out = root / "pairs.h5"
    stats = build_pairs_from_model(root / "colmap" / "sparse", root / "scene" / "images", out, OPTIONS, workers=1)
    return {"root": root, "model": root / "colmap" / "sparse", "images": root / "scene" / "images", "h5": out,
            "stats": stats}


def stored_pairs(path: Path) -> list[list[str]]:
    with h5py.File(path, "r") as f:
        return json.loads(f.attrs["sfmcli_from_model"])["pairs"]


def contents(path: Path) -> list[dict]:
    with OANetH5(path) as ds:
        return [ds[i] for i in range(len(ds))]


def test_labels_agree_with_the_renderers_exact_labels(scene):
    cams = read_cameras(scene["images"].parent / "cameras.txt")
    feats = {n: extract_sift(load_image(scene["images"] / n).image, 2000) for n in cams}
    pairs = stored_pairs(scene["h5"])
    assert len(pairs) == scene["stats"].total == 15  # every pair of 6 views is covisible here
    agreement = []
    for item, (a, b) in zip(contents(scene["h5"]), pairs, strict=True):
        m = match_nn(feats[a].descriptors, feats[b].descriptors, ratio=1.0)
        T = relative_pose(cams[a].R, cams[a].t, cams[b].R, cams[b].t)
        R, t = T[:3, :3], T[:3, 3] / np.linalg.norm(T[:3, 3])
        x0 = normalize_keypoints(feats[a].keypoints[m.idx0], cams[a].K)
        x1 = normalize_keypoints(feats[b].keypoints[m.idx1], cams[b].K)
        exact = symmetric_epipolar_distance(x0, x1, essential_from_pose(R, t)) < INLIER_THRESHOLD
        assert len(item["ys"]) == len(exact)
        np.testing.assert_allclose(item["ratios"], m.ratio)
        agreement.append(np.mean((item["ys"] < INLIER_THRESHOLD) == exact))
        assert max(pose_error(R, t, item["R"], item["t"])) < 1.5
        assert 0.5 * cams[a].K[0, 0] < item["K0"][0, 0] < 2 * cams[a].K[0, 0]
    assert np.mean(agreement) > 0.98 and min(agreement) > 0.95


def test_sift_keep_scale_is_used_and_part_of_the_options(scene, tmp_path):
    options = PairOptions(min_covisible=20, max_keypoints=300, sift_keep="scale")
    out = tmp_path / "scale.h5"
    build_pairs_from_model(scene["model"], scene["images"], out, options, workers=1)
    a, b = stored_pairs(out)[0]
    feats = [extract_sift(load_image(scene["images"] / n).image, 300, keep=keep) for keep in ("scale", "response")
             for n in (a, b)]
    first = contents(out)[0]
    np.testing.assert_allclose(first["ratios"], match_nn(feats[0].descriptors, feats[1].descriptors, ratio=1.0).ratio)
    assert len(first["ratios"]) != len(match_nn(feats[2].descriptors, feats[3].descriptors, ratio=1.0)) or \
        not np.allclose(first["ratios"], match_nn(feats[2].descriptors, feats[3].descriptors, ratio=1.0).ratio)
    with pytest.raises(InputError, match="other options"):
        build_pairs_from_model(scene["model"], scene["images"], out,
                               PairOptions(min_covisible=20, max_keypoints=300, sift_keep="response"), workers=1)


def test_downscaled_images_keep_full_size_labels(scene, tmp_path):
    """--image-scale 0.5: SIFT of the half-size images, keypoints mapped back to full size, so the labels still
    agree with the renderer's exact ones; the scale is part of the options."""
    out = tmp_path / "half.h5"
    build_pairs_from_model(scene["model"], scene["images"], out, PairOptions(min_covisible=20, image_scale=0.5),
                           workers=1)
    cams = read_cameras(scene["images"].parent / "cameras.txt")
    full = contents(scene["h5"])
    agreement = []
    for item, (a, b), ref in zip(contents(out), stored_pairs(out), full, strict=False):
        T = relative_pose(cams[a].R, cams[a].t, cams[b].R, cams[b].t)
        E = essential_from_pose(T[:3, :3], T[:3, 3] / np.linalg.norm(T[:3, 3]))
        x = item["xs"].astype(np.float64)
        exact = symmetric_epipolar_distance(x[:, :2], x[:, 2:], E) < INLIER_THRESHOLD
        agreement.append(np.mean((item["ys"] < INLIER_THRESHOLD) == exact))
        assert len(item["ys"]) != len(ref["ys"]) or not np.allclose(item["ys"], ref["ys"])  # other keypoints
    assert len(agreement) >= 10 and np.mean(agreement) > 0.98
    # keypoints left at half size would fail the epipolar test: the inlier shares stay those of full size
    share = [np.mean(c["ys"] < INLIER_THRESHOLD) for c in contents(out)]
    assert np.mean(share) > 0.6 * np.mean([np.mean(c["ys"] < INLIER_THRESHOLD) for c in full])
    with pytest.raises(InputError, match="other options"):
        build_pairs_from_model(scene["model"], scene["images"], out, PairOptions(min_covisible=20), workers=1)
    with pytest.raises(InputError, match="--image-scale"):
        build_pairs_from_model(scene["model"], scene["images"], tmp_path / "x.h5",
                               PairOptions(min_covisible=20, image_scale=1.5), workers=1)


def test_selection_bounds_and_cap(scene):
    rec = load_model(scene["model"])
    everything = select_pairs(rec, OPTIONS)
    assert all(p.covisible >= 20 for p in everything)
    narrow = select_pairs(rec, PairOptions(min_covisible=20, max_rotation_deg=10.0))
    assert narrow and len(narrow) < len(everything) and all(p.rotation_deg <= 10.0 for p in narrow)
    capped = select_pairs(rec, PairOptions(min_covisible=20, max_pairs_per_image=2))
    counts: dict[str, int] = {}
    for p in capped:
        counts[p.name0] = counts.get(p.name0, 0) + 1
        counts[p.name1] = counts.get(p.name1, 0) + 1
    assert max(counts.values()) <= 2 and len(capped) >= 4
    assert capped == select_pairs(rec, PairOptions(min_covisible=20, max_pairs_per_image=2))  # deterministic


def test_images_with_implausible_cameras_are_left_out(scene, tmp_path):
    """A camera that bundle adjustment ran away with (as COLMAP produced for one photo collection: f = 8.6e5 px,
    k = -6e5) fails COLMAP's bogus-parameter test: its image gets no pairs, the others keep theirs, and every
    stored value is finite."""
    rec = load_model(scene["model"])
    bad = rec.images[sorted(rec.reg_image_ids())[0]]
    assert len({rec.images[i].camera_id for i in rec.reg_image_ids()}) == 6  # one camera per image
    camera = rec.cameras[bad.camera_id]
    camera.params = [8.6e5, camera.params[1], camera.params[2], -6.0e5]
    model = tmp_path / "model"
    model.mkdir()
    rec.write(str(model))
    pairs = select_pairs(load_model(model), OPTIONS)
    assert pairs and all(bad.name not in (p.name0, p.name1) for p in pairs)
    assert len(pairs) == 10  # the 15 pairs of 6 views less the 5 of the bad one
    out = tmp_path / "pairs.h5"
    stats = build_pairs_from_model(model, scene["images"], out, OPTIONS, workers=1)
    assert stats.implausible_images == 1 and stats.total == 10
    assert all(np.isfinite(item[key]).all() for item in contents(out) for key in ("xs", "ys"))


def test_resume_text_model_and_workers_give_the_same_file(scene, tmp_path):
    reference = contents(scene["h5"])

    class Stop(Exception):
        pass

    def stop_after_five(done: int, selected: int, skipped: int) -> None:
        if done == 5:
            raise Stop

    # text model (as COLMAP's model_converter writes it), interrupted after 5 pairs, then resumed with 2 workers
    text = tmp_path / "text"
    text.mkdir()
    load_model(scene["model"]).write_text(text)
    out = tmp_path / "resumed.h5"
    with pytest.raises(Stop):
        build_pairs_from_model(text, scene["images"], out, OPTIONS, workers=1, progress=stop_after_five)
    assert len(OANetH5(out)) == 5
    stats = build_pairs_from_model(text, scene["images"], out, OPTIONS, workers=2)
    assert (stats.written, stats.total) == (10, 15)
    again = build_pairs_from_model(text, scene["images"], out, OPTIONS, workers=2)
    assert again.written == 0 and again.total == 15
    for a, b in zip(contents(out), reference, strict=True):
        for key in ("xs", "ys", "R", "t", "ratios", "mutuals", "K0", "K1"):
            np.testing.assert_allclose(a[key], b[key], rtol=1e-6, atol=1e-9, err_msg=key)


def test_each_image_is_extracted_once(scene, tmp_path, monkeypatch):
    from sfmcli.datasets import from_model

    calls: list[str] = []
    real = from_model._features

    def counting(args):
        calls.append(Path(args[0]).name)
        return real(args)

    monkeypatch.setattr(from_model, "_features", counting)
    out = tmp_path / "once.h5"
    stats = build_pairs_from_model(scene["model"], scene["images"], out, OPTIONS, workers=1)
    assert stats.total == 15 and sorted(calls) == sorted(set(calls)) and len(calls) == 6
    for a, b in zip(contents(out), contents(scene["h5"]), strict=True):
        np.testing.assert_array_equal(a["xs"], b["xs"])


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sfmcli", "dataset", "from-model", *args], capture_output=True,
                          text=True, timeout=300)


def one_error_line(proc: subprocess.CompletedProcess, text: str) -> None:
    assert proc.returncode == 2, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("Error:")]
    assert len(errors) == 1 and text in errors[0], proc.stderr
    assert "Traceback" not in proc.stderr


def test_cli_builds_and_reports_user_errors(scene, tmp_path):
    out = tmp_path / "cli.h5"
    proc = run_cli(str(scene["model"]), "--images", str(scene["images"]), "--output", str(out),
                   "--min-covisible", "20", "--workers", "1")
    assert proc.returncode == 0, proc.stderr
    assert "15 pairs" in proc.stdout and len(OANetH5(out)) == 15
    one_error_line(run_cli(str(out), "--images", str(tmp_path), "--output", str(tmp_path / "a.h5")),
                   "COLMAP model folder not found")
    one_error_line(run_cli(str(tmp_path), "--images", str(scene["images"]), "--output", str(tmp_path / "a.h5")),
                   "no COLMAP model in")
    one_error_line(run_cli(str(scene["model"]), "--images", str(scene["images"]), "--output", str(tmp_path / "b.h5"),
                           "--min-covisible", "1000000"), "no image pair of the model")
    small = tmp_path / "small"
    small.mkdir()
    for path in sorted(scene["images"].iterdir()):
        cv2.imwrite(str(small / path.name), cv2.resize(cv2.imread(str(path)), (320, 240)))
    one_error_line(run_cli(str(scene["model"]), "--images", str(small), "--output", str(tmp_path / "c.h5"),
                           "--min-covisible", "20"), "do not match the model")
    (small / "0003.png").unlink()
    one_error_line(run_cli(str(scene["model"]), "--images", str(small), "--output", str(tmp_path / "c.h5"),
                           "--min-covisible", "20"), "is not in")
    one_error_line(run_cli(str(scene["model"]), "--images", str(scene["images"]), "--output", str(out),
                           "--min-covisible", "30"), "other options")
    assert not (tmp_path / "b.h5").exists() and not (tmp_path / "c.h5").exists()
