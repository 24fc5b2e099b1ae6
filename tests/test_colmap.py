"""Tests for sfmcli.colmap and `sfmcli colmap` on a tiny rendered scene (5 views, 320x240, known cameras):
database contents, mapping with pycolmap's own incremental_mapping, GT alignment, resume after an
interruption, overwrite protection, unreadable / duplicate / featureless images, COLMAP's verification."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from sfmcli import batch
from sfmcli.batch import ImageEntry, StopRequested
from sfmcli.colmap import (
    ColmapOptions,
    assign_cameras,
    colmap_camera,
    connected_images,
    database_contents,
    reconstruct,
    run_colmap,
)
from sfmcli.datasets.cameras import read_cameras
from sfmcli.errors import InputError
from sfmcli.features import Features, colmap_descriptors, colmap_keypoints
from sfmcli.pipeline import MatchConfig
from sfmcli.synth.render import render_scene, write_scene
from tests.test_pipeline import textured_image

CONFIG = MatchConfig(prune=False, max_keypoints=1000)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """A rendered scene: images/0000.png ... 0005.png and cameras.txt."""
    out = tmp_path_factory.mktemp("scene")
    write_scene(render_scene(0, num_views=6, image_size=(320, 240), max_rotation_deg=20), out)
    return out


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> str:
    return str(tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module")
def reference(scene, cache, tmp_path_factory) -> tuple[Path, dict]:
    """One uninterrupted run (database + model) shared by several tests."""
    out = tmp_path_factory.mktemp("ref") / "out"
    summary = run_colmap([scene / "images"], out, CONFIG, ColmapOptions(camera_mode="single", cache_dir=cache,
                                                                          gt_cameras=str(scene / "cameras.txt")))
    return out, summary


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sfmcli", "colmap", *args], capture_output=True, text=True,
                          timeout=120)


def test_descriptor_and_keypoint_conversion():
    desc = np.zeros((2, 128), np.float32)
    desc[0, 0] = 1.0
    desc[1, :4] = 0.5
    out = colmap_descriptors(desc)
    assert out.dtype == np.uint8 and out[0, 0] == 255 and out[1, 0] == 255 and out[1, 4] == 0
    unit = np.full((1, 128), 1 / np.sqrt(128), np.float32)
    assert colmap_descriptors(unit)[0, 0] == round(512 / np.sqrt(128))
    feat = Features(np.array([[10.0, 20.0]], np.float32), unit, np.ones(1, np.float32), np.array([4.0], np.float32),
                    np.array([90.0], np.float32), (64, 48))
    kp = colmap_keypoints(feat)
    assert kp.shape == (1, 4) and np.allclose(kp[0], [10.5, 20.5, 2.0, np.pi / 2])


def test_assign_cameras_modes(tmp_path):
    images = [ImageEntry(n, tmp_path / n) for n in ("a/1.png", "a/2.png", "b/3.png")]
    sizes = {"a/1.png": (64, 48), "a/2.png": (64, 48), "b/3.png": (64, 48)}
    assert len(assign_cameras(images, sizes, "single")) == 1
    folders = assign_cameras(images, sizes, "per-folder")
    assert [c.images for c in folders] == [["a/1.png", "a/2.png"], ["b/3.png"]]
    per_image = assign_cameras(images, sizes, "per-image")
    assert len(per_image) == 3 and per_image[0].source == "prior"
    assert np.allclose(per_image[0].K, [[1.2 * 64, 0, 31.5], [0, 1.2 * 64, 23.5], [0, 0, 1]])  # the centre
    sizes["b/3.png"] = (48, 64)
    with pytest.raises(InputError, match="single.*one size"):
        assign_cameras(images, sizes, "single")
    assert len(assign_cameras(images, sizes, "per-folder")) == 2


def test_database_contents_and_pycolmap_mapping(reference, scene, tmp_path):
    out, summary = reference
    db_path = out / "database.db"
    with pycolmap.Database.open(db_path) as db:
        assert db.num_images() == 6 and db.num_cameras() == 1 and db.num_frames() == 6 and db.num_rigs() == 1
        assert db.num_matched_image_pairs() == 15 and db.num_verified_image_pairs() >= 12
        image = db.read_image_with_name("0000.png")
        kp = db.read_keypoints(image.image_id)
        desc = db.read_descriptors(image.image_id)
        assert kp.shape[1] == 4 and len(kp) > 100 and np.asarray(desc.data).dtype == np.uint8
        assert desc.type == pycolmap.FeatureExtractorType.SIFT and np.asarray(desc.data).shape == (len(kp), 128)
        pair_ids, tvgs = db.read_two_view_geometries()
        _, matches = db.read_all_matches()
        for pid, tvg in zip(pair_ids, tvgs, strict=True):
            # no EXIF focal lengths: verified with the fundamental matrix (COLMAP's rule)
            assert tvg.config == pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED and tvg.F is not None
            raw = db.read_matches(*pycolmap.pair_id_to_image_pair(pid))
            assert len(tvg.inlier_matches) >= 15
            assert {tuple(m) for m in tvg.inlier_matches} <= {tuple(m) for m in raw}
    # pycolmap's own incremental mapping on our database registers every view
    models = pycolmap.incremental_mapping(db_path, scene / "images", tmp_path)
    assert max(m.num_reg_images() for m in models.values()) == 6
    # and so did the command, with the model written as binary and close to the GT cameras after alignment
    assert summary["registered_images"] == 6 and summary["num_points3d"] > 50
    assert (out / "sparse" / "0" / "images.bin").is_file()
    assert summary["mean_reprojection_error"] < 1.5 and summary["mean_track_length"] > 2
    gt = summary["gt_alignment"]
    assert gt["num_aligned"] == 6 and gt["rotation_error_deg"]["max"] < 3.0
    assert 0 < gt["relative_rotation_error_deg"]["median"] <= gt["relative_rotation_error_deg"]["max"] < 6.0
    assert gt["center_error"]["max"] < 0.1 * gt["scene_radius"]
    assert set(summary["timings_s"]) >= {"extract", "match", "database", "mapping", "total"}


def test_global_mapper(reference, scene, tmp_path):
    out, _ = reference
    models, _ = reconstruct(out / "database.db", scene / "images", tmp_path, mapper="global")
    assert max(m.num_reg_images() for m in models.values()) == 6


def test_reference_run_maps_once_and_records_it(reference):
    out, summary = reference
    assert connected_images(out / "database.db") == 6
    assert summary["mapping_runs"] == [{"seed": 0, "init_min_tri_angle": 16.0, "abs_pose_min_num_inliers": 30,
                                        "registered_images": 6, "num_points3d": summary["num_points3d"]}]


def test_mapping_reruns_until_every_connected_image_registers(reference, scene, tmp_path, monkeypatch):
    """Scripted mapper results (registered images per run): reruns with the next seed and half the initial
    triangulation angle and COLMAP's two-view minimum of inliers for a new image, keeps the best run's models in
    the output folder and removes the others."""
    out, _ = reference
    calls = []

    class Model:
        def __init__(self, n: int) -> None:
            self.n = n

        def num_reg_images(self) -> int:
            return self.n

        def reg_image_ids(self) -> list[int]:
            return list(range(1, self.n + 1))  # the reference scene's 6 images are all verified partners

        def num_points3D(self) -> int:
            return 10 * self.n

    def fake(database, images, folder, options, **callbacks):
        calls.append((options.random_seed, options.mapper.init_min_tri_angle, options.mapper.abs_pose_min_num_inliers))
        n = script[len(calls) - 1]
        (Path(folder) / "0").mkdir()
        (Path(folder) / "0" / f"run{len(calls)}").touch()
        return {0: Model(n)}

    monkeypatch.setattr(pycolmap, "incremental_mapping", fake)
    script = [2, 5, 3]
    (tmp_path / "sparse.run4").mkdir()  # left by a run killed while mapping
    models, runs = reconstruct(out / "database.db", scene / "images", tmp_path / "sparse", seed=7)
    assert calls == [(7, 16.0, 30), (8, 8.0, 15), (9, 4.0, 15)]
    assert [r["registered_images"] for r in runs] == script and models[0].n == 5
    assert [p.name for p in (tmp_path / "sparse" / "0").iterdir()] == ["run2"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sparse"]
    calls.clear()
    script = [3, 6, 1]  # 6 = every connected image: no third run
    models, runs = reconstruct(out / "database.db", scene / "images", tmp_path / "again", attempts=3)
    assert len(calls) == 2 and models[0].n == 6 and sorted(p.name for p in tmp_path.iterdir()) == ["again", "sparse"]
    calls.clear()
    script = [1]
    reconstruct(out / "database.db", scene / "images", tmp_path / "once", attempts=1)
    assert len(calls) == 1



def test_a_rerun_is_due_only_for_images_with_partners_in_the_model():
    """Two scenes joined by a stray verified pair (4-5): the second scene in a model of its own does not call
    for another run; its images in no model do, and so does an image of the first scene with three verified
    partners in its model, or any image when the model is empty or smaller than three images."""
    from sfmcli.colmap.mapping import _can_grow

    class Model:
        def __init__(self, ids) -> None:
            self.ids = list(ids)

        def reg_image_ids(self) -> list[int]:
            return self.ids

        def num_reg_images(self) -> int:
            return len(self.ids)

        def num_points3D(self) -> int:
            return 0

    edges = [(a, b) for a in range(1, 5) for b in range(a + 1, 5)] + [(5, 6), (6, 7), (5, 7), (4, 5)]
    partners: dict[int, set[int]] = {}
    for a, b in edges:
        partners.setdefault(a, set()).add(b)
        partners.setdefault(b, set()).add(a)
    joined = [set(range(1, 8))]
    assert not _can_grow({0: Model([1, 2, 3, 4]), 1: Model([5, 6, 7])}, joined, partners)
    assert _can_grow({0: Model([1, 2, 3, 4])}, joined, partners)  # 5-7 are in no model, with partners
    assert not _can_grow({0: Model([1, 2, 3, 4]), 1: Model([5, 7])}, joined, partners)  # 6: two partners
    assert _can_grow({0: Model([1, 2, 3])}, joined, partners)  # 4 has three
    assert _can_grow({0: Model([1, 2])}, joined, partners)  # a two-image model: two partners are enough
    assert _can_grow({}, joined, partners)
    assert not _can_grow({0: Model(range(1, 8))}, joined, partners)

def test_interrupted_run_resumes_to_the_same_database(reference, scene, cache, tmp_path):
    out = tmp_path / "out"
    options = ColmapOptions(camera_mode="single", cache_dir=cache, reconstruct=False, max_pairs=4)
    with pytest.raises(StopRequested):
        run_colmap([scene / "images"], out, CONFIG, options)
    assert not (out / "database.db").exists()
    journal = out / ".sfmcli" / "journal"
    assert len(batch.PairJournal(journal, {}).load()) == 4
    (journal / ".chunk-000001.x1y2.npz").write_bytes(b"half-written by a killed run")
    summary = run_colmap([scene / "images"], out, CONFIG, ColmapOptions(camera_mode="single", cache_dir=cache,
                                                                        reconstruct=False, resume=True))
    assert summary["num_pairs"] == 15 and summary["models"] == []
    ref = database_contents(reference[0] / "database.db")
    got = database_contents(out / "database.db")
    assert got["cameras"] == ref["cameras"] and got["images"] == ref["images"]
    for key in ("keypoints", "descriptors", "matches"):
        assert got[key].keys() == ref[key].keys()
        assert all(np.array_equal(got[key][k], ref[key][k]) for k in ref[key])
    assert got["two_view_geometries"].keys() == ref["two_view_geometries"].keys()
    for k, (config, inliers, *models) in ref["two_view_geometries"].items():
        got_config, got_inliers, *got_models = got["two_view_geometries"][k]
        assert got_config == config and np.array_equal(got_inliers, inliers)
        for a, b in zip(models, got_models, strict=True):
            assert (a is None and b is None) or np.allclose(a, b)
    assert not (out / ".sfmcli" / "journal").exists()
    # a run killed after the database moved in leaves its journal: resuming again maps the existing database
    # without matching anything and removes the journal
    batch.PairJournal(journal, {"left": "by a killed run"}).start(resume=False)
    again = run_colmap([scene / "images"], out, CONFIG, ColmapOptions(camera_mode="single", cache_dir=cache,
                                                                      resume=True))
    assert again["registered_images"] == 6 and "match" not in again["timings_s"]
    assert not journal.exists()


def test_cli_refuses_to_overwrite_and_reports_empty_folders(reference, scene, tmp_path):
    out, _ = reference
    before = (out / "database.db").stat().st_mtime_ns
    res = run_cli(str(scene / "images"), "--output", str(out), "--prune", "never", "-q")
    assert res.returncode == 2 and "already exists" in res.stderr and "--overwrite" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    assert (out / "database.db").stat().st_mtime_ns == before
    (tmp_path / "empty").mkdir()
    res = run_cli(str(tmp_path / "empty"), "--output", str(tmp_path / "o"), "--prune", "never", "-q")
    assert res.returncode == 2 and "no images" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    res = run_cli(str(scene / "images"), "--output", str(tmp_path / "o"), "--camera-mode", "weird", "-q")
    assert res.returncode == 2 and "--camera-mode" in res.stderr


def test_cli_skips_bad_duplicate_and_featureless_images(scene, cache, tmp_path):
    """Two input folders (one duplicate name), a corrupt file and a blank image: the run completes, reports
    them, and writes a database and models with the rest; then --overwrite with --verify colmap replaces it."""
    extra = tmp_path / "extra"
    extra.mkdir()
    (extra / "0000.png").write_bytes((scene / "images" / "0000.png").read_bytes())  # duplicate name
    (extra / "broken.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    cv2.imwrite(str(extra / "blank.png"), np.full((240, 320), 128, np.uint8))  # no features
    out, summary_json = tmp_path / "out", tmp_path / "summary.json"
    args = [str(scene / "images"), str(extra), "--output", str(out), "--prune", "never", "--camera-mode", "per-image",
            "--cache-dir", cache, "--workers", "2", "--json", str(summary_json), "--export-txt", "--export-ply"]
    res = run_cli(*args)
    assert res.returncode == 0, res.stderr
    assert "duplicate image name" in res.stdout and "broken.jpg" in res.stdout and "blank.png" in res.stdout
    summary = json.loads(summary_json.read_text())
    assert summary["num_images"] == 7 and summary["registered_images"] == 6
    assert {"num_images", "registered_images", "num_points3d", "mean_track_length", "mean_reprojection_error",
            "models", "timings_s"} <= set(summary)
    model = Path(summary["models"][0])
    assert (model / "images.txt").is_file() and (model / "points3D.ply").is_file()
    with pycolmap.Database.open(out / "database.db") as db:
        names = {im.name for im in db.read_all_images()}
        assert names == {f"000{i}.png" for i in range(6)} | {"blank.png"}
        assert db.num_keypoints_for_image(db.read_image_with_name("blank.png").image_id) == 0
    # --verify colmap: only raw matches from us, COLMAP's own verification fills the geometries
    res = run_cli(*args, "--overwrite", "--verify", "colmap", "--no-reconstruct", "--workers", "1")
    assert res.returncode == 0, res.stderr
    assert not (out / "sparse").exists()
    with pycolmap.Database.open(out / "database.db") as db:
        assert db.num_verified_image_pairs() >= 12 and db.num_matched_image_pairs() >= 15
        ids, tvgs = db.read_two_view_geometries()
        assert any(len(t.inlier_matches) >= 15 for t in tvgs)


def test_gt_cameras_reader(scene, tmp_path):
    cams = read_cameras(scene / "cameras.txt")
    assert len(cams) == 6 and cams["0000.png"].width == 320
    R = cams["0000.png"].R
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-6)
    bad = tmp_path / "bad.txt"
    bad.write_text("0000.png 1 2 3\n")
    with pytest.raises(InputError, match="bad.txt:1"):
        read_cameras(bad)


def test_two_view_geometry_configs_and_pixel_convention():
    """E / F / H results become CALIBRATED / UNCALIBRATED / PLANAR geometries whose F and H hold for
    COLMAP's pixel convention (keypoints + 0.5)."""
    from sfmcli.colmap import two_view_geometry
    from sfmcli.geometry import essential_from_pose

    rng = np.random.default_rng(0)
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    R, _ = cv2.Rodrigues(np.array([0.05, -0.1, 0.02]))
    t = np.array([1.0, 0.1, 0.2]) / np.linalg.norm([1.0, 0.1, 0.2])
    X = np.c_[rng.uniform(-1, 1, (40, 2)), rng.uniform(4, 6, 40)]
    x0 = (X @ K.T)[:, :2] / X[:, 2:]
    X1 = X @ R.T + t
    x1 = (X1 @ K.T)[:, :2] / X1[:, 2:]
    matches = np.c_[np.arange(40), np.arange(40)].astype(np.int32)
    E = essential_from_pose(R, t)
    F = np.linalg.inv(K).T @ E @ np.linalg.inv(K)
    common = dict(name0="a", name1="b", status="ok", matches=matches, scores=np.ones(40, np.float32),
                  kept=np.ones(40, bool), inliers=np.ones(40, bool))
    C = pycolmap.TwoViewGeometryConfiguration
    h0, h1 = np.c_[x0 + 0.5, np.ones(40)], np.c_[x1 + 0.5, np.ones(40)]  # COLMAP pixels
    for geometry, extra, config in (("essential", {"E": E, "R": R, "t": t}, C.CALIBRATED),
                                    ("fundamental", {"F": F, "E": E}, C.UNCALIBRATED)):
        tvg = two_view_geometry(batch.PairResult(geometry=geometry, **common, **extra), K, K)
        assert tvg.config == config and len(tvg.inlier_matches) == 40
        Fc = np.asarray(tvg.F)
        algebraic = np.abs(np.sum(h1 * (h0 @ Fc.T), axis=1)) / np.linalg.norm(Fc)
        assert algebraic.max() < 1e-9
    H = np.array([[1.1, 0.02, 5.0], [-0.01, 0.95, -3.0], [1e-4, 0, 1]])
    tvg = two_view_geometry(batch.PairResult(geometry="homography", H=H, **common), K, K)
    assert tvg.config == C.PLANAR
    p = np.asarray(tvg.H) @ h0.T
    q = np.c_[x0, np.ones(40)] @ H.T
    assert np.allclose((p[:2] / p[2]).T, q[:, :2] / q[:, 2:] + 0.5)
    few = dict(common, inliers=np.arange(40) < 10)
    assert two_view_geometry(batch.PairResult(geometry="essential", E=E, R=R, t=t, **few), K, K) is None


def test_a_prior_camera_has_colmaps_image_centre_as_principal_point():
    """Our pixel centres are at integers, COLMAP's at +0.5: the prior's centre ((w-1)/2, (h-1)/2) must land on
    COLMAP's (w/2, h/2), the principal point COLMAP's own pipeline starts from."""
    spec = assign_cameras([ImageEntry("a.png", Path("a.png"))], {"a.png": (1024, 683)}, "single")[0]
    cam = colmap_camera(spec, "SIMPLE_RADIAL")
    np.testing.assert_allclose(cam.params[list(cam.principal_point_idxs())], [512.0, 341.5])


def test_an_interrupted_journal_is_refused_without_resume_or_overwrite(scene, cache, tmp_path):
    """The matched pairs of an interrupted run are never discarded silently: a rerun without --resume is refused
    (naming --resume and --overwrite); --overwrite discards them."""
    out = tmp_path / "out"
    options = ColmapOptions(camera_mode="single", cache_dir=cache, reconstruct=False, max_pairs=2)
    with pytest.raises(StopRequested):
        run_colmap([scene / "images"], out, CONFIG, options)
    journal = out / ".sfmcli" / "journal"
    with pytest.raises(InputError, match="--resume .* --overwrite"):
        run_colmap([scene / "images"], out, CONFIG, ColmapOptions(camera_mode="single", cache_dir=cache,
                                                                  reconstruct=False))
    assert len(batch.PairJournal(journal, {}).load()) == 2
    res = run_cli(str(scene / "images"), "-o", str(out), "--prune", "never", "--max-keypoints", "1000",
                  "--camera-mode", "single", "--cache-dir", cache, "--no-reconstruct", "-q")
    assert res.returncode == 2 and res.stderr.startswith("Error: ") and len(res.stderr.strip().splitlines()) == 1
    summary = run_colmap([scene / "images"], out, CONFIG, ColmapOptions(camera_mode="single", cache_dir=cache,
                                                                        reconstruct=False, overwrite=True))
    assert summary["num_pairs"] == 15 and not journal.exists()


def test_resume_with_other_settings_is_refused_on_a_finished_database(reference, scene, cache):
    """--resume on a finished output reuses its database only when it was made with the same settings."""
    out, _ = reference
    before = (out / "database.db").stat().st_mtime_ns
    other = dataclasses.replace(CONFIG, ratio=0.7)
    with pytest.raises(InputError, match=r"other settings \(ratio\)"):
        run_colmap([scene / "images"], out, other, ColmapOptions(camera_mode="single", cache_dir=cache,
                                                                 resume=True))
    assert (out / "database.db").stat().st_mtime_ns == before
    again = run_colmap([scene / "images"], out, CONFIG, ColmapOptions(camera_mode="single", cache_dir=cache,
                                                                      resume=True))
    assert again["registered_images"] == 6


def test_no_model_is_exit_1_with_one_line_and_no_colmap_log(tmp_path):
    """Photos that share nothing: no verified pair, no model: exit 1, one `Error:` line saying why, the summary's
    "registered 0 of 2 in 0 models", and none of COLMAP's own log lines."""
    folder = tmp_path / "unrelated"
    folder.mkdir()
    for seed in (1, 2):
        cv2.imwrite(str(folder / f"{seed}.png"), textured_image(320, 240, seed=seed))
    res = run_cli(str(folder), "-o", str(tmp_path / "out"), "--prune", "never", "--max-keypoints", "1000")
    assert res.returncode == 1, res.stderr
    assert res.stderr.strip().splitlines()[-1].startswith("Error: no model was made: no image pair was verified")
    assert "registered" in res.stdout and "0 of 2 in 0 models" in res.stdout
    for text in (res.stdout, res.stderr):
        assert not any(line[:1] in "IWEF" and line[1:5].isdigit() for line in text.splitlines()), text
