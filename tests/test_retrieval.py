"""Tests for sfmcli.retrieval, `sfmcli pairs retrieval` and `sfmcli colmap --pairs retrieval:K`: spec parsing and
errors, the K most similar images on synthetic descriptors of two scenes, the cache and resuming, and a mixed
folder of two rendered scenes split into one model per scene."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sfmcli import batch, retrieval
from sfmcli.colmap import ColmapOptions, run_colmap
from sfmcli.datasets.pairs import read_pairs
from sfmcli.errors import InputError
from sfmcli.features import Features
from sfmcli.pipeline import MatchConfig
from sfmcli.synth.render import render_scene, write_scene

CONFIG = MatchConfig(prune=False, max_keypoints=1000)


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sfmcli", *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("spec, message", [
    ("retrieval:0", "K >= 1"), ("retrieval:x", "K >= 1"), ("retrieval", "K >= 1"), ("retrievals:3", "K >= 1"),
    ("retrieval:10+", "empty part"), ("retrieval:3+sequential:0", "sequential"),
    ("retrieval:3+nofile.txt", "not found"),
])
def test_bad_specs(spec, message):
    with pytest.raises(InputError, match=message):
        retrieval.check_spec(spec)


def test_spec_union_and_estimate(tmp_path):
    retrieval.check_spec("retrieval:10+sequential:5")
    assert retrieval.split_spec("retrieval:10+sequential:5") == ["retrieval:10", "sequential:5"]
    odd = tmp_path / "a+b.txt"  # an existing file is one part, '+' or not
    odd.write_text("x.png y.png\n")
    assert retrieval.split_spec(str(odd)) == [str(odd)]
    assert retrieval.estimate_num_pairs("retrieval:10+sequential:5", 100) == 100 * 10 + 95 * 5 + 4 + 3 + 2 + 1
    assert retrieval.estimate_num_pairs("retrieval:10", 5) == 10  # at most every pair
    names = [f"{i}.png" for i in range(6)]
    pairs, _ = retrieval.make_pairs("sequential:1+exhaustive", names)
    assert pairs[:5] == batch.sequential_pairs(names, 1) and len(pairs) == 15
    with pytest.raises(InputError, match="features"):
        retrieval.make_pairs("retrieval:2", names)


def two_scene_features(per_scene: int = 8, seed: int = 0) -> tuple[list[str], retrieval.FeatureSource]:
    """Names a/0..  b/0.. and their features: each image shows 300 of its scene's 600 'points' (descriptors
    with noise), so that images of one scene share descriptors and the two scenes share none."""
    rng = np.random.default_rng(seed)
    names, feats = [], {}
    for scene in "ab":
        points = rng.random((600, 128), np.float32) ** 4
        for i in range(per_scene):
            d = points[rng.choice(600, 300, replace=False)] + 0.02 * rng.random((300, 128), np.float32)
            name = f"{scene}/{i}.png"
            names.append(name)
            feats[name] = Features(rng.random((300, 2), np.float32) * 100, d / np.linalg.norm(d, axis=1, keepdims=True),
                                   np.ones(300, np.float32), np.full(300, 4.0, np.float32),
                                   rng.random(300, np.float32) * 360, (100, 100))
    calls = []

    def source(name: str) -> Features:
        calls.append(name)
        return feats[name]

    source.calls = calls
    return names, source


def test_retrieval_pairs_within_scenes_cached_and_resumed(tmp_path):
    names, source = two_scene_features()
    pairs = retrieval.retrieval_pairs(names, source, 3, tmp_path, {"sift": 1})
    assert pairs and all(a.split("/")[0] == b.split("/")[0] for a, b in pairs)  # never across scenes
    partners = {n: {b for a, b in pairs if a == n} | {a for a, b in pairs if b == n} for n in names}
    assert all(len(p) >= 3 for p in partners.values())
    assert len(pairs) <= 3 * len(names) and len(set(map(frozenset, pairs))) == len(pairs)
    assert not list(tmp_path.glob("features-*.db"))  # removed once every image is queried
    # cached: the same pairs without reading any feature
    source.calls.clear()
    assert retrieval.retrieval_pairs(names, source, 3, tmp_path, {"sift": 1}) == pairs and not source.calls
    # resumed: half of the queries (and a torn line) left by a killed run -> only the rest is queried
    journal = next(tmp_path.glob("neighbours-*.jsonl"))
    lines = journal.read_text().splitlines()
    journal.write_text("\n".join(lines[:8]) + '\n{"query": "a/1.p')
    assert retrieval.retrieval_pairs(names, source, 3, tmp_path, {"sift": 1}) == pairs
    # other settings: another cache entry
    assert len(list(tmp_path.glob("vocab-*.bin"))) == 1
    retrieval.retrieval_pairs(names, source, 2, tmp_path, {"sift": 1})
    assert len(list(tmp_path.glob("vocab-*.bin"))) == 2


def test_retrieval_k_of_all_images_is_exhaustive(tmp_path):
    names, source = two_scene_features(per_scene=3)
    assert retrieval.retrieval_pairs(names, source, 5, tmp_path) == batch.exhaustive_pairs(names)
    assert retrieval.retrieval_pairs(names, source, 50, tmp_path) == batch.exhaustive_pairs(names)
    assert not source.calls
    with pytest.raises(InputError, match="K >= 1"):
        retrieval.retrieval_pairs(names, source, 0, tmp_path)


@pytest.fixture(scope="module")
def mixed(tmp_path_factory) -> Path:
    """A folder of two rendered scenes: a/0000.png ... a/0005.png and b/0000.png ... b/0005.png."""
    root = tmp_path_factory.mktemp("mixed")
    for seed, scene in enumerate("ab"):
        write_scene(render_scene(seed, num_views=6, image_size=(320, 240), max_rotation_deg=20), root / f"s{scene}")
        (root / "images" / scene).parent.mkdir(exist_ok=True)
        (root / f"s{scene}" / "images").rename(root / "images" / scene)
    return root / "images"


def test_pairs_command(mixed, tmp_path):
    out = tmp_path / "pairs.txt"
    res = run_cli("pairs", "retrieval", str(mixed), "-r", "-o", str(out), "--k", "3", "--features", "match-pairs",
                  "--cache-dir", str(tmp_path / "cache"), "--work-dir", str(tmp_path / "work"), "--workers", "1")
    assert res.returncode == 0, res.stderr
    assert "WARNING" not in res.stderr and "clustering" not in res.stderr  # no k-means (faiss) log lines
    lines = [line.split() for line in out.read_text().splitlines()]
    assert f"{len(lines)} pairs for 12 images" in res.stdout
    assert 12 * 3 // 2 <= len(lines) <= 12 * 3 and all(len(p) == 2 for p in lines)
    # two renderings of one texture generator look alike; still above chance (5 of an image's 11 others)
    assert sum(a.split("/")[0] == b.split("/")[0] for a, b in lines) >= 0.6 * len(lines)
    assert all(sum(n in p for p in lines) >= 3 for n in {n for p in lines for n in p})
    # the API gives the same file
    retrieval.run_pairs([mixed], tmp_path / "api.txt", MatchConfig(), 3, recursive=True,
                        cache_dir=tmp_path / "cache", work_dir=tmp_path / "work2", workers=1)
    assert (tmp_path / "api.txt").read_text() == out.read_text()
    # a pairs file that match-pairs reads
    assert {(p.name0, p.name1) for p in read_pairs(out, require_gt=False)} == {tuple(p) for p in lines}


@pytest.mark.parametrize("args, message", [
    (["pairs", "retrieval", "IMAGES", "-o", "OUT", "--k", "0"], "Error: --k must be at least 1"),
    (["colmap", "IMAGES", "-o", "OUTDIR", "--pairs", "retrieval:0"], "Error: --pairs retrieval needs"),
    (["colmap", "IMAGES", "-o", "OUTDIR", "--pairs", "retrieval:5+"], "Error: --pairs: empty part"),
])
def test_cli_errors(mixed, tmp_path, args, message):
    args = [str(mixed) if a == "IMAGES" else str(tmp_path / "p.txt") if a == "OUT" else
            str(tmp_path / "o") if a == "OUTDIR" else a for a in args]
    res = run_cli(*args)
    assert res.returncode == 2 and res.stderr.strip().splitlines() == [res.stderr.strip()], res.stderr
    assert res.stderr.startswith(message), res.stderr
    assert not (tmp_path / "p.txt").exists()


def test_mixed_folder_is_split_into_its_scenes(mixed, tmp_path):
    out = tmp_path / "out"
    summary = run_colmap([mixed], out, CONFIG, ColmapOptions(pairs="retrieval:3+sequential:1", recursive=True,
                                                             cache_dir=str(tmp_path / "cache")))
    assert summary["num_pairs"] >= 12 and "pairs" in summary["timings_s"]
    detail = summary["models_detail"]
    assert len(detail) >= 2 and len(summary["models"]) == len(detail)
    import pycolmap

    scenes = []
    for path in summary["models"][:2]:
        names = {im.name for im in pycolmap.Reconstruction(path).images.values() if im.has_pose}
        folders = {n.split("/")[0] for n in names}
        assert len(folders) == 1, names  # no model mixes the two scenes
        scenes.append((folders.pop(), len(names)))
    assert {s for s, _ in scenes} == {"a", "b"} and all(n >= 5 for _, n in scenes)
    assert [d["registered_images"] for d in detail[:2]] == [n for _, n in scenes]
    # each scene was mapped on its own
    assert {r["scene"] for r in summary["mapping_runs"]} == {0, 1}
    assert all(r["scene_images"] >= r["registered_images"] for r in summary["mapping_runs"])
    # the summary JSON of the CLI reports each model's registered images
    res = run_cli("colmap", str(mixed), "-r", "-o", str(tmp_path / "cli"), "--pairs", "retrieval:3+sequential:1",
                  "--prune", "never", "--max-keypoints", "1000", "--cache-dir", str(tmp_path / "cache"),
                  "--workers", "1", "--json", str(tmp_path / "s.json"))
    assert res.returncode == 0, res.stderr
    assert "models (registered images)" in res.stdout and "WARNING" not in res.stderr
    total = sum(m["registered_images"] for m in json.loads((tmp_path / "s.json").read_text())["models_detail"])
    assert f"{total} of 12 in " in res.stdout
    assert [m["registered_images"] for m in json.loads((tmp_path / "s.json").read_text())["models_detail"]][:2] == \
        [d["registered_images"] for d in detail[:2]]

    # the scenes mapped by two processes: the same models, to the last bit (one mapper thread, same seeds)
    import pycolmap

    from sfmcli.colmap import image_root, reconstruct

    root = image_root(batch.collect_images([mixed], recursive=True)[0], tmp_path / "links")
    one, runs_one = reconstruct(out / "database.db", root, tmp_path / "one", min_model_size=3)
    two, runs_two = reconstruct(out / "database.db", root, tmp_path / "two", min_model_size=3, workers=2)
    assert runs_two == runs_one and len(two) == len(one) >= 2
    for k in one:
        a, b = pycolmap.Reconstruction(tmp_path / "one" / str(k)), pycolmap.Reconstruction(tmp_path / "two" / str(k))
        assert {i.name: i.cam_from_world().matrix().tobytes() for i in a.images.values() if i.has_pose} == \
            {i.name: i.cam_from_world().matrix().tobytes() for i in b.images.values() if i.has_pose}
        assert sorted(p.xyz.tobytes() for p in a.points3D.values()) == \
            sorted(p.xyz.tobytes() for p in b.points3D.values())
    assert not [p.name for p in tmp_path.iterdir() if ".scene" in p.name]  # no scene folder left


def test_retrieval_ranks_by_the_largest_scale_features(tmp_path, monkeypatch):
    """Images of one scene share their large features; a/i and b/i share many small ones (clutter): with
    every feature the clutter pairs the scenes, with the largest-scale ones only the scene does."""
    rng = np.random.default_rng(1)
    scenes = {s: rng.random((300, 128), np.float32) ** 4 for s in "ab"}
    clutter = [rng.random((450, 128), np.float32) ** 4 for _ in range(6)]
    names, feats = [], {}
    for s in "ab":
        for i in range(6):
            big = scenes[s][rng.choice(300, 150, replace=False)]
            d = np.concatenate([big, clutter[i]]) + 0.02 * rng.random((600, 128), np.float32)
            sizes = np.concatenate([np.full(150, 16.0), np.full(450, 2.0)]).astype(np.float32)
            names.append(f"{s}/{i}.png")
            feats[names[-1]] = Features(rng.random((600, 2), np.float32) * 100,
                                        d / np.linalg.norm(d, axis=1, keepdims=True), np.ones(600, np.float32),
                                        sizes, rng.random(600, np.float32) * 360, (100, 100))

    def across(cap: int) -> int:
        monkeypatch.setattr(retrieval, "QUERY_FEATURES", cap)
        pairs = retrieval.retrieval_pairs(names, feats.__getitem__, 2, tmp_path / str(cap), {"sift": 1})
        return sum(a.split("/")[0] != b.split("/")[0] for a, b in pairs)

    assert across(-1) > 0  # every feature: the clutter wins
    assert across(150) == 0
