"""The cluster path (docs/cluster.md): `match-pairs --colmap` shards merged and imported by `colmap --matches` give
the database and model of the single-machine `colmap --pairs FILE`; files of other settings or other images are
refused with one line. With a running SLURM controller, the same through `sbatch --array`, one task killed and
requeued (benchmarks/cluster/recipe.py); without one that test skips."""

from __future__ import annotations

import itertools
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from benchmarks.cluster import recipe
from sfmcli.colmap import database_contents
from sfmcli.synth.render import render_scene, write_scene

SFMCLI = [sys.executable, "-m", "sfmcli"]


def cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([*SFMCLI, *map(str, args)], capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    """A rendered 5-view scene, its exhaustive pairs file, two `match-pairs --colmap` shards merged."""
    root = tmp_path_factory.mktemp("cluster")
    write_scene(render_scene(4, num_views=5, image_size=(320, 240), max_rotation_deg=20), root / "scene")
    images = root / "scene" / "images"
    names = sorted(p.name for p in images.iterdir())
    (root / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in itertools.combinations(names, 2)))
    for i in range(2):
        res = cli("match-pairs", "--pairs", root / "pairs.txt", "--images", images, "-o", root / f"s{i}.h5",
                  "--shard", f"{i}/2", "--colmap", "--max-keypoints", "1000", "--cache-dir", root / "cache",
                  "--workers", "1", "-q")
        assert res.returncode == 0, res.stderr
    res = cli("match-pairs", "--merge", root / "s0.h5", root / "s1.h5", "-o", root / "merged.h5")
    assert res.returncode == 0, res.stderr
    return root


def test_colmap_from_shards_equals_colmap_on_the_same_pairs(shards):
    images = shards / "scene" / "images"
    one = cli("colmap", images, "-o", shards / "single", "--pairs", shards / "pairs.txt", "--max-keypoints", "1000",
              "--workers", "1", "-q", "--json", shards / "single.json")
    assert one.returncode == 0, one.stderr
    imported = cli("colmap", images, "-o", shards / "imported", "--matches", shards / "merged.h5", "-q",
                   "--json", shards / "imported.json")
    assert imported.returncode == 0, imported.stderr
    a, b = (database_contents(shards / d / "database.db") for d in ("single", "imported"))
    ga, gb = a["two_view_geometries"], b["two_view_geometries"]
    assert len(ga) >= 8 and ga.keys() == gb.keys()
    assert all(ga[k][0] == gb[k][0] and np.array_equal(ga[k][1], gb[k][1]) for k in ga)
    assert a["images"] == b["images"] and all(np.array_equal(a["keypoints"][i], b["keypoints"][i]) for i in a["images"])
    import json

    sa, sb = (json.loads((shards / f"{n}.json").read_text()) for n in ("single", "imported"))
    assert sa["registered_images_total"] == sb["registered_images_total"] == 5
    assert sa["num_points3d"] == sb["num_points3d"]


def test_colmap_from_shards_with_colmaps_own_verification(shards, tmp_path):
    """--matches with --verify colmap: the shards' inlier matches as raw matches, COLMAP's verification, a model."""
    import json

    res = cli("colmap", shards / "scene" / "images", "-o", tmp_path / "v", "--matches", shards / "merged.h5",
              "--verify", "colmap", "-q", "--json", tmp_path / "v.json")
    assert res.returncode == 0, res.stderr
    summary = json.loads((tmp_path / "v.json").read_text())
    assert summary["verified_pairs"] >= 8 and summary["registered_images_total"] == 5


def test_colmap_refuses_matches_of_other_settings_or_images(shards, tmp_path):
    images = shards / "scene" / "images"
    plain = tmp_path / "plain.h5"  # match-pairs without --colmap: its own intrinsics
    res = cli("match-pairs", "--pairs", shards / "pairs.txt", "--images", images, "-o", plain, "--max-keypoints",
              "500", "--prune", "never", "--cache-dir", tmp_path / "cache", "--workers", "1", "-q")
    assert res.returncode == 0, res.stderr
    res = cli("colmap", images, "-o", tmp_path / "a", "--matches", plain)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1
    assert res.stderr.startswith("Error: --matches") and "match-pairs --colmap" in res.stderr
    res = cli("colmap", images, "-o", tmp_path / "b", "--matches", shards / "merged.h5", "--camera-mode", "single")
    assert res.returncode == 2 and "colmap:single:auto" in res.stderr
    other = tmp_path / "other"  # the same names, other (smaller) images
    other.mkdir()
    for p in images.iterdir():
        cv2.imwrite(str(other / p.name), cv2.resize(cv2.imread(str(p)), (160, 120)))
    res = cli("colmap", other, "-o", tmp_path / "c", "--matches", shards / "merged.h5")
    assert res.returncode == 2 and "files are of other images" in res.stderr and len(res.stderr.splitlines()) == 1
    few = tmp_path / "few"
    few.mkdir()
    shutil.copy(next(images.iterdir()), few)
    res = cli("colmap", few, "-o", tmp_path / "d", "--matches", shards / "merged.h5")
    assert res.returncode == 2 and "not among the inputs" in res.stderr
    assert not (tmp_path / "d" / "database.db").exists()


@pytest.mark.slow
def test_the_recipe_on_a_real_slurm(tmp_path):
    """Steps 3-4 of the cluster path through sbatch: the merged shards give the single-machine model, and a task
    killed part-way and requeued leaves merged files identical to the uninterrupted ones."""
    if not recipe.slurm_running():
        pytest.skip("no SLURM controller answers (bash benchmarks/cluster/slurm.sh start)")
    photos = tmp_path / "photos"
    for seed in (5, 6):
        write_scene(render_scene(seed, num_views=6, image_size=(320, 240), max_rotation_deg=20), tmp_path / f"s{seed}")
        (photos / f"scene{seed}").parent.mkdir(exist_ok=True)
        (tmp_path / f"s{seed}" / "images").rename(photos / f"scene{seed}")
    code = recipe.main(["--photos", str(photos), "--collections", "scene5,scene6", "--work", str(tmp_path / "w"),
                        "--k", "4", "--shards", "2", "--kill-after", "0", "--json", str(tmp_path / "r.json")])
    import json

    report = json.loads((tmp_path / "r.json").read_text())
    assert code == 0, report
    assert report["same_verified_pairs_and_inliers"] and report["killed_run_identical"]
