"""Tests for sfmcli.batch and `sfmcli match-pairs`: pair lists and shards, the hloc HDF5 layout checked against
the GT poses of a tiny rendered scene, resume after an interruption, shards + merge, the process pool."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from sfmcli import batch
from sfmcli.datasets.pairs import read_pairs
from sfmcli.errors import InputError
from sfmcli.geometry import essential_from_pose, normalize_keypoints, sampson_distance
from sfmcli.pipeline import MatchConfig
from sfmcli.synth.render import render_scene, write_scene

CONFIG = MatchConfig(prune=False, max_keypoints=800)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """A rendered scene (5 views, 320x240) with images/, cameras.txt, pairs_with_gt.txt and an hloc pairs file
    pairs.txt (the 10 pairs, one of them repeated reversed)."""
    out = tmp_path_factory.mktemp("scene")
    write_scene(render_scene(1, num_views=5, image_size=(320, 240), max_rotation_deg=20), out)
    lines = [f"{p.name0} {p.name1}" for p in read_pairs(out / "pairs_with_gt.txt")]
    (out / "pairs.txt").write_text("\n".join(lines + ["0001.png 0000.png", "# a comment"]) + "\n")
    return out


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> str:
    return str(tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module")
def full(scene, cache, tmp_path_factory) -> Path:
    """The uninterrupted, unsharded output."""
    out = tmp_path_factory.mktemp("full") / "matches.h5"
    summary = batch.run_match_pairs(scene / "pairs.txt", scene / "images", out, CONFIG, cache_dir=cache)
    assert summary["num_pairs"] == 10 and summary["matched"] == 10 and summary["ok"] == 10
    return out


def read_all(path: Path) -> dict:
    """{hdf5 dataset path: array} of a whole file."""
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
    return out


def assert_same_files(a: Path, b: Path) -> None:
    da, db = read_all(a), read_all(b)
    assert da.keys() == db.keys()
    for k in da:
        assert np.array_equal(da[k], db[k]), k


def test_pair_lists_and_shards(tmp_path):
    names = ["a", "b", "c", "d"]
    assert batch.exhaustive_pairs(names) == [("a", "b"), ("a", "c"), ("a", "d"), ("b", "c"), ("b", "d"), ("c", "d")]
    assert batch.sequential_pairs(names, 2) == [("a", "b"), ("a", "c"), ("b", "c"), ("b", "d"), ("c", "d")]
    assert batch.make_pairs("sequential:1", names)[0] == [("a", "b"), ("b", "c"), ("c", "d")]
    pairs = batch.exhaustive_pairs([str(i) for i in range(10)])
    shards = [batch.shard_pairs(pairs, f"{i}/3") for i in range(3)]
    assert sum(shards, []) == pairs and all(14 <= len(s) <= 16 for s in shards)
    for bad in ("3/3", "1", "a/b", "-1/2"):
        with pytest.raises(InputError, match="--shard"):
            batch.shard_pairs(pairs, bad)
    with pytest.raises(InputError, match="sequential"):
        batch.make_pairs("sequential:0", names)
    f = tmp_path / "pairs.txt"
    f.write_text("a b\nb a\nc c\na zz\n# comment\nc d\n")
    pairs, unknown = batch.make_pairs(str(f), names)
    assert pairs == [("a", "b"), ("c", "d")] and [s.name for s in unknown] == ["zz"]
    with pytest.raises(InputError, match="exhaustive"):
        batch.make_pairs(str(tmp_path / "missing.txt"), names)


def test_collect_images(tmp_path):
    (tmp_path / "a" / "sub").mkdir(parents=True)
    for name in ("a/1.JPG", "a/2.png", "a/notes.txt", "a/sub/3.ppm"):
        (tmp_path / name).write_bytes(b"x")
    images, skipped = batch.collect_images([tmp_path / "a"])
    assert [e.name for e in images] == ["1.JPG", "2.png"] and not skipped
    images, _ = batch.collect_images([tmp_path / "a"], recursive=True)
    assert [e.name for e in images] == ["1.JPG", "2.png", "sub/3.ppm"]
    images, skipped = batch.collect_images([tmp_path / "a", tmp_path / "a" / "2.png"])
    assert len(images) == 2 and [s.name for s in skipped] == ["2.png"]
    with pytest.raises(InputError, match="no images.*--recursive"):
        batch.collect_images([tmp_path / "a" / "sub" / ".."  / ".." ])


def test_hloc_layout_and_matches_agree_with_gt(full, scene):
    gt = {(p.name0, p.name1): p for p in read_pairs(scene / "pairs_with_gt.txt")}
    feats = batch.features_path_for(full)
    close = []
    with h5py.File(full, "r") as fm, h5py.File(feats, "r") as ff:
        assert "sfmcli_settings" in fm.attrs
        assert sorted(ff) == [f"000{i}.png" for i in range(5)]
        for (n0, n1), p in gt.items():
            kp0, kp1 = ff[n0]["keypoints"][()], ff[n1]["keypoints"][()]
            assert kp0.shape[1] == 2 and ff[n0]["descriptors"].shape == (128, len(kp0))
            m0 = fm[batch.pair_key(n0, n1)]["matches0"][()]
            scores = fm[batch.pair_key(n0, n1)]["matching_scores0"][()]
            assert m0.shape == (len(kp0),) and m0.dtype == np.int32 and scores.shape == m0.shape
            valid = m0 > -1
            assert valid.sum() >= 30 and m0.max() < len(kp1) and np.all(scores[~valid] == 0)
            # the inliers satisfy the GT epipolar geometry (Sampson error in pixels)
            x0 = normalize_keypoints(kp0[valid].astype(np.float64), p.K0)
            x1 = normalize_keypoints(kp1[m0[valid]].astype(np.float64), p.K1)
            err_px = np.sqrt(sampson_distance(x0, x1, essential_from_pose(p.R, p.t))) * p.K0[0, 0]
            assert np.median(err_px) < 1.0 and np.mean(err_px < 3.0) > 0.7
            close.append(err_px < 3.0)
    assert np.mean(np.concatenate(close)) > 0.9


def test_resume_skips_done_pairs_and_matches_uninterrupted(full, scene, cache, tmp_path):
    out = tmp_path / "matches.h5"
    with pytest.raises(batch.StopRequested):
        batch.run_match_pairs(scene / "pairs.txt", scene / "images", out, CONFIG, cache_dir=cache, max_pairs=3)
    assert not out.exists() and (tmp_path / "matches.h5.partial").is_dir()
    summary = batch.run_match_pairs(scene / "pairs.txt", scene / "images", out, CONFIG, cache_dir=cache)
    assert summary["resumed"] == 3 and summary["matched"] == 7
    assert not (tmp_path / "matches.h5.partial").exists()
    assert_same_files(out, full)
    assert_same_files(batch.features_path_for(out), batch.features_path_for(full))
    again = batch.run_match_pairs(scene / "pairs.txt", scene / "images", out, CONFIG, cache_dir=cache)
    assert again["already_done"] == 10 and again["matched"] == 0
    other = MatchConfig(prune=False, max_keypoints=800, ratio=0.7)
    with pytest.raises(InputError, match="other settings.*--overwrite"):
        batch.run_match_pairs(scene / "pairs.txt", scene / "images", out, other, cache_dir=cache)


def test_shards_in_a_process_pool_merge_to_the_full_output(full, scene, cache, tmp_path):
    shards = [tmp_path / f"matches-{i}.h5" for i in range(2)]
    for i, path in enumerate(shards):
        summary = batch.run_match_pairs(scene / "pairs.txt", scene / "images", path, CONFIG, workers=2 - i,
                                        shard=f"{i}/2", cache_dir=cache)
        assert summary["num_pairs"] == 5
    res = subprocess.run([sys.executable, "-m", "sfmcli", "match-pairs", "--merge", "--output",
                          str(tmp_path / "merged.h5"), *map(str, sorted(tmp_path.glob("matches-*.h5")))],
                         capture_output=True, text=True, timeout=60)  # the glob also finds the features files
    assert res.returncode == 0, res.stderr
    assert "10 pairs" in res.stdout
    assert_same_files(tmp_path / "merged.h5", full)
    assert_same_files(batch.features_path_for(tmp_path / "merged.h5"), batch.features_path_for(full))


def test_cli_errors(scene, tmp_path):
    def run(*args):
        return subprocess.run([sys.executable, "-m", "sfmcli", "match-pairs", *args], capture_output=True,
                              text=True, timeout=60)

    res = run("--output", str(tmp_path / "m.h5"))
    assert res.returncode == 2 and "--pairs and --images are required" in res.stderr
    res = run("--pairs", str(tmp_path / "nope.txt"), "--images", str(scene / "images"), "-o", str(tmp_path / "m.h5"),
              "--prune", "never")
    assert res.returncode == 2 and "nope.txt" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    res = run("--merge", "-o", str(tmp_path / "m.h5"), str(tmp_path / "missing.h5"))
    assert res.returncode == 2 and "missing.h5" in res.stderr


def test_pruned_matching(scene, cache, tmp_path):
    """With the pruner (a tiny untrained network: only the machinery is checked), the scores are its inlier
    probabilities."""
    import torch

    from sfmcli.model.config import SFMambaConfig
    from sfmcli.model.sfmambanet import SFMambaNet
    from sfmcli.pruner import save_checkpoint

    torch.manual_seed(0)
    weights = tmp_path / "tiny.pt"
    save_checkpoint(weights, SFMambaNet(SFMambaConfig(dim=16, fourier_dim=8, num_clusters=8, knn=4)), "full")
    config = MatchConfig(max_keypoints=300, weights=str(weights), device="cpu")
    out = tmp_path / "pruned.h5"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as in a pool worker; fast even when the machine is busy
    try:
        summary = batch.run_match_pairs(scene / "pairs.txt", scene / "images", out, config, shard="0/3",
                                        cache_dir=cache)
    finally:
        torch.set_num_threads(threads)
    assert summary["matched"] == 3 and summary["ok"] + summary["failed"] == 3
    with h5py.File(out, "r") as f:
        scores = f[batch.pair_key("0000.png", "0001.png")]["matching_scores0"][()]
        m0 = f[batch.pair_key("0000.png", "0001.png")]["matches0"][()]
    assert np.all((scores >= 0) & (scores <= 1)) and np.all(scores[m0 < 0] == 0)


def test_a_corrupt_weights_file_stops_the_run_with_its_error(scene, cache, tmp_path):
    """In this process the pruner loads in the background while features are extracted; its failure still
    ends the run with the weights error, and no output file is written."""
    from sfmcli.errors import WeightsError

    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    out = tmp_path / "m.h5"
    with pytest.raises(WeightsError):
        batch.run_match_pairs(scene / "pairs.txt", scene / "images", out,
                              MatchConfig(max_keypoints=300, weights=str(bad), device="cpu"), workers=1,
                              cache_dir=cache)
    assert not out.exists()


def test_auto_workers_start_one_process_per_16_pairs(monkeypatch):
    monkeypatch.setattr(batch.os, "cpu_count", lambda: 8)
    assert [batch.auto_workers(n) for n in (0, 10, 31, 32, 50, 1000)] == [1, 1, 1, 2, 3, 4]
    monkeypatch.setattr(batch.os, "cpu_count", lambda: 2)
    assert batch.auto_workers(1000) == 2


def test_cli_every_pair_skipped_is_an_error(scene, tmp_path):
    """When no pair can be matched (every image unreadable or missing), the command fails with one `Error:`
    line and writes no output at all."""
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "a.png").write_bytes(b"not a png")
    (tmp_path / "pairs.txt").write_text("a.png b.png\n")
    out = tmp_path / "m.h5"
    res = subprocess.run([sys.executable, "-m", "sfmcli", "match-pairs", "--pairs", str(tmp_path / "pairs.txt"),
                          "--images", str(tmp_path / "images"), "-o", str(out), "--prune", "never", "-q"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and res.stderr.startswith("Error: ") and len(res.stderr.strip().splitlines()) == 1
    assert "none of the 1 pairs" in res.stderr and "a.png" in res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["images", "pairs.txt"]


def test_connected_groups():
    groups = batch.connected_groups([(1, 2), (3, 4), (2, 5), (6, 6)], nodes=[7, 1])
    assert sorted(map(sorted, groups)) == [[1, 2, 5], [3, 4], [6], [7]]
    assert batch.connected_groups([]) == []
