"""HPatches reader and benchmark on a tiny generated set with known homographies."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from sfmcli.datasets.hpatches import load_hpatches, read_homography
from sfmcli.errors import InputError
from sfmcli.evaluation.cache import FeatureCache
from sfmcli.evaluation.hpatches import evaluate_hpatches
from sfmcli.evaluation.methods import MethodRunner, parse_methods
from sfmcli.evaluation.metrics import corner_error
from sfmcli.features import Features
from sfmcli.geometry import image_size_K
from sfmcli.pipeline import MatchConfig

SIZE = (320, 240)


def texture(seed: int) -> np.ndarray:
    """A 320x240 gray texture with blobs at several scales and some shapes (plenty of SIFT keypoints)."""
    rng = np.random.default_rng(seed)
    w, h = SIZE
    img = np.zeros((h, w), np.float32)
    for sigma in (1.5, 4.0, 10.0):
        img += cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), sigma) * sigma
    img = (img - img.min()) / (img.max() - img.min()) * 255
    for _ in range(25):
        c = tuple(int(v) for v in rng.integers(0, (w, h)))
        cv2.circle(img, c, int(rng.integers(3, 15)), float(rng.integers(0, 255)), -1)
    return img.astype(np.uint8)


def write_sequence(root: Path, name: str, seed: int) -> None:
    """Six images of a texture: i_* by brightness changes (H = identity), v_* by mild homographies."""
    rng = np.random.default_rng(seed)
    folder = root / name
    folder.mkdir(parents=True)
    base = texture(seed)
    cv2.imwrite(str(folder / "1.ppm"), cv2.cvtColor(base, cv2.COLOR_GRAY2BGR))
    w, h = SIZE
    corners = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    for k in range(2, 7):
        if name.startswith("i_"):
            H = np.eye(3)
            img = np.clip(base.astype(np.float32) * (0.6 + 0.15 * k) + 5 * k, 0, 255).astype(np.uint8)
        else:
            moved = corners + rng.uniform(-1, 1, (4, 2)).astype(np.float32) * 6 * k
            H = cv2.getPerspectiveTransform(corners, moved)
            img = cv2.warpPerspective(base, H, SIZE, borderMode=cv2.BORDER_REFLECT)
        cv2.imwrite(str(folder / f"{k}.ppm"), cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
        (folder / f"H_1_{k}").write_text("\n".join(" ".join(f"{v:.12g}" for v in row) for row in H) + "\n")


@pytest.fixture(scope="module")
def hp_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("hpatches")
    write_sequence(root, "i_tex", 1)
    write_sequence(root, "v_tex", 2)
    return root


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sfmcli", "hpatches-eval", *args], capture_output=True,
                          text=True, timeout=120)


def test_reader_layout_and_filter(hp_root):
    pairs = load_hpatches(hp_root)
    assert [(p.sequence, p.index) for p in pairs[:2]] == [("i_tex", 2), ("i_tex", 3)]
    assert len(pairs) == 10 and {p.split for p in pairs} == {"i", "v"}
    assert np.allclose(pairs[0].H, np.eye(3))
    assert [p.sequence for p in load_hpatches(hp_root, ["v_"])] == ["v_tex"] * 5
    with pytest.raises(InputError, match="matches no sequence"):
        load_hpatches(hp_root, ["x_"])


def test_reader_errors(tmp_path):
    bad = tmp_path / "H"
    bad.write_text("1 0 0\n0 1\n0 0 1\n")
    with pytest.raises(InputError, match=f"malformed homography file {bad}"):
        read_homography(bad)
    bad.write_text("1 0 0\n0 one 0\n0 0 1\n")
    with pytest.raises(InputError, match="malformed"):
        read_homography(bad)
    with pytest.raises(InputError, match="no HPatches sequences"):
        load_hpatches(tmp_path)
    with pytest.raises(InputError, match="not a folder"):
        load_hpatches(tmp_path / "missing")


def test_classical_methods_are_near_perfect(hp_root, tmp_path):
    methods = parse_methods("ransac,magsac,gc-ransac,gms+magsac")
    runner = MethodRunner(MatchConfig(max_keypoints=500, ratio=1.0, threshold_px=3.0, geometry="homography",
                                      confidence=0.99999))
    report = evaluate_hpatches(load_hpatches(hp_root), methods, runner, FeatureCache(tmp_path, 500))
    for name in ("ransac", "magsac", "gc-ransac"):
        s = report.summary(name)
        assert s["acc@3"] == 100.0 and s["i"]["acc@3"] == 100.0 and s["v"]["acc@10"] == 100.0, (name, s)
        assert s["failures"] == 0
    assert report.summary("gms+magsac")["acc@10"] >= 80.0
    assert report.num_pairs == 10


def test_shuffled_correspondences_fail(hp_root):
    cache = FeatureCache(None, 500)
    pair = load_hpatches(hp_root, ["v_tex"])[-1]
    f0, f1 = cache.get(pair.image0), cache.get(pair.image1)
    perm = np.random.default_rng(0).permutation(len(f1))
    shuffled = Features(f1.keypoints[perm], f1.descriptors, f1.scores, f1.sizes, f1.angles, f1.image_size)
    runner = MethodRunner(MatchConfig(max_keypoints=500, ratio=1.0, threshold_px=3.0, geometry="homography"))
    (method,) = parse_methods("magsac")
    K0, K1 = image_size_K(f0.image_size), image_size_K(f1.image_size)
    good = runner.match(method, f0, f1, K0, K1)
    bad = runner.match(method, f0, shuffled, K0, K1)
    assert corner_error(pair.H, good.H, f0.image_size) < 3.0
    assert corner_error(pair.H, bad.H, f0.image_size) > 10.0


def test_cli_outputs_and_cache(hp_root, tmp_path):
    out = tmp_path / "out"
    args = [str(hp_root), "--methods", "magsac,gc-ransac", "--max-keypoints", "500", "--cache-dir",
            str(tmp_path / "cache"), "--json", str(out / "r.json"), "--csv", str(out / "r.csv"), "--plot",
            str(out / "r.png")]
    first = run_cli(*args)
    assert first.returncode == 0, first.stderr
    assert "12 extracted" in first.stdout and "gc-ransac" in first.stdout
    data = json.loads((out / "r.json").read_text())
    assert data["pairs"] == 10 and list(data["methods"]) == ["magsac", "gc-ransac"]
    s = data["methods"]["magsac"]
    assert {"acc@3", "acc@5", "acc@10", "i", "v", "time_ms"} <= set(s)
    assert s["acc@3"] == 100.0 and set(s["v"]) == {"acc@3", "acc@5", "acc@10"}
    rows = (out / "r.csv").read_text().splitlines()
    assert rows[0].startswith("sequence,split,pair,method,corner_error_px") and len(rows) == 21
    assert (out / "r.png").read_bytes()[:4] == b"\x89PNG"
    again = run_cli(*args[:-6], "--sequences", "v_")
    assert again.returncode == 0, again.stderr
    assert "6 cached / 0 extracted" in again.stdout


@pytest.mark.parametrize("damage, message", [
    (lambda root: (root / "v_tex" / "4.ppm").unlink(), "image not found: {root}/v_tex/4.ppm"),
    (lambda root: (root / "v_tex" / "H_1_3").write_text("1 2 3\n"), "malformed homography file {root}/v_tex/H_1_3"),
])
def test_cli_errors_name_the_file(hp_root, tmp_path, damage, message):
    root = tmp_path / "hp"
    write_sequence(root, "v_tex", 2)
    damage(root)
    res = run_cli(str(root), "--methods", "magsac", "--no-cache")
    assert res.returncode == 2
    (line,) = res.stderr.strip().splitlines()
    assert line.startswith(f"Error: {message.format(root=root)}")
