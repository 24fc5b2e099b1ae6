"""`sfmcli match` through a subprocess: a good run (JSON + drawing) and every kind of bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.test_pipeline import write_plane_pair

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def run(*args, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sfmcli", "match", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, timeout=300)


def assert_user_error(proc: subprocess.CompletedProcess, message: str, code: int = 2) -> None:
    assert proc.returncode == code, proc.stderr
    assert "Traceback" not in proc.stderr
    assert message in proc.stderr


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    """Plane pair, a blank image (no keypoints), two unrelated noise images, broken files, a folder."""
    folder = tmp_path_factory.mktemp("cli")
    p0, p1 = write_plane_pair(folder)
    rng = np.random.default_rng(0)
    out = {"plane0": p0, "plane1": p1, "folder": folder}
    cv2.imwrite(str(folder / "blank.png"), np.full((100, 100), 128, np.uint8))
    for i in range(2):
        noise = cv2.GaussianBlur(rng.integers(0, 255, (200, 200)).astype(np.uint8), (0, 0), 2)
        cv2.imwrite(str(folder / f"noise{i}.png"), noise)
    (folder / "corrupt.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is not really a jpeg" * 10)
    (folder / "empty.png").write_bytes(b"")
    (folder / "junk.bin").write_bytes(rng.integers(0, 255, 1000, dtype=np.uint8).tobytes())
    out.update({name: folder / f"{name}.png" for name in ("blank", "noise0", "noise1", "empty")})
    out["corrupt"] = folder / "corrupt.jpg"
    out["junk"] = folder / "junk.bin"
    return out


def test_good_run_writes_json_and_drawing(images, tmp_path):
    out_json, out_png = tmp_path / "res" / "m.json", tmp_path / "m.png"
    proc = run(images["plane0"], images["plane1"], "--prune", "never", "--geometry", "homography",
               "--json", out_json, "--draw", out_png, "--seed", "1")
    assert proc.returncode == 0, proc.stderr
    for label in ("keypoints", "matches", "kept by the pruner", "final inliers", "model", "intrinsics",
                  "timings (ms)", "features"):
        assert label in proc.stdout
    data = json.loads(out_json.read_text())
    assert data["status"] == "ok" and data["num_inliers"] > 100 and data["H"] is not None
    assert data["config"]["seed"] == 1 and data["intrinsics_source"] == ["prior", "prior"]
    assert data["timings_ms"]["total"] > 0
    picture = cv2.imread(str(out_png))
    assert picture.shape == (360, 960, 3)
    assert not list(tmp_path.glob(".*"))  # no temporary files left behind


def test_a_drawing_is_a_png_or_jpeg_and_every_output_makes_its_folder(images, tmp_path):
    """--draw x.gif is refused before any work (one line, exit 2); --draw and --json make their missing folders,
    as every output does."""
    proc = run(images["plane0"], images["plane1"], "--prune", "never", "--draw", tmp_path / "m.gif")
    assert proc.returncode == 2 and proc.stderr.strip().count("\n") == 0
    assert proc.stderr.startswith("Error: --draw") and "write a .png or .jpg picture" in proc.stderr
    assert not (tmp_path / "m.gif").exists()
    proc = run(images["plane0"], images["plane1"], "--prune", "never", "--geometry", "homography",
               "--draw", tmp_path / "a" / "m.png", "--json", tmp_path / "b" / "m.json", "-q")
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "a" / "m.png").is_file() and (tmp_path / "b" / "m.json").is_file()


def test_no_prune_never_imports_torch(images):
    """torch's import is about a second of a cold process; a run without the pruner must not pay it."""
    code = ("import sys; from sfmcli.cli import cli\n"
            "cli.main(['match', *sys.argv[1:], '--prune', 'never', '-q'], standalone_mode=False)\n"
            "assert 'torch' not in sys.modules, 'torch imported'")
    proc = subprocess.run([sys.executable, "-c", code, str(images["plane0"]), str(images["plane1"])],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr


def test_a_pair_the_gate_settles_never_imports_torch(tmp_path):
    """--prune auto (the default) on a pair whose classical fit is conclusive: the answer without the pruner, and
    torch never imported; the JSON says the pruner did not run and why."""
    scene = Path(__file__).resolve().parents[1] / "examples" / "scene" / "images"
    k = "630.4505,630.4505,313.7943,236.8307"
    code = ("import sys; from sfmcli.cli import run\n"
            "assert run(['match', *sys.argv[1:]]) == 0\n"
            "assert 'torch' not in sys.modules, 'torch imported'")
    proc = subprocess.run([sys.executable, "-c", code, str(scene / "0000.png"), str(scene / "0001.png"),
                           "--intrinsics0", k, "--intrinsics1", k, "-q", "--json", str(tmp_path / "m.json")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    data = json.loads((tmp_path / "m.json").read_text())
    assert data["pruner_ran"] is False and data["gate"].startswith("settled") and data["model_from"] == "classical"


def test_the_side_information_weights_solve_an_example_pair(tmp_path):
    """weights/full_side.pt (the ratio, orientation and scale changes as inputs) through `match`, plain NN, the
    pruner on: the pose of two views of examples/scene within a degree of the ground truth."""
    root = Path(__file__).resolve().parents[1]
    scene = root / "examples" / "scene" / "images"
    k = "630.4505,630.4505,313.7943,236.8307"
    proc = run(scene / "0000.png", scene / "0001.png", "--intrinsics0", k, "--intrinsics1", k, "--ratio", "1.0",
               "--prune", "always", "--weights", root / "weights" / "full_side.pt", "-q", "--json", tmp_path / "m.json")
    assert proc.returncode == 0, proc.stderr
    data = json.loads((tmp_path / "m.json").read_text())
    assert data["pruner_ran"] is True and data["num_inliers"] >= 100
    gt = {}
    for line in (root / "examples" / "scene" / "pairs_with_gt.txt").read_text().splitlines():
        parts = line.split()
        gt[(parts[0], parts[1])] = np.array(parts[22:38], float).reshape(4, 4)  # after the names, rotations, K0, K1
    T = gt[("0000.png", "0001.png")]
    R = np.asarray(data["R"])
    angle = np.degrees(np.arccos(np.clip((np.trace(R.T @ T[:3, :3]) - 1) / 2, -1, 1)))
    assert angle < 1.0


def test_no_prune_still_works_with_a_deprecation_line(images, tmp_path):
    proc = run(images["plane0"], images["plane1"], "--no-prune", "--geometry", "homography", "-q", "--json",
               tmp_path / "m.json")
    assert proc.returncode == 0 and "--no-prune is deprecated; use --prune never" in proc.stderr
    assert json.loads((tmp_path / "m.json").read_text())["pruner_ran"] is False
    proc = run(images["plane0"], images["plane1"], "--no-prune", "--prune", "always")
    assert proc.returncode == 2 and proc.stderr.startswith("Error: give one of --prune always and --no-prune")


def test_essential_with_user_K_and_max_size(images, tmp_path):
    out_json = tmp_path / "e.json"
    proc = run(images["plane0"], images["plane1"], "--prune", "never", "--K1", "500,500,240,180", "--K2",
               "500,500,240,180", "--max-size", "240", "--json", out_json, "--estimator", "gc-ransac")
    data = json.loads(out_json.read_text())
    assert data["intrinsics_source"] == ["user", "user"] and data["K0"][0][0] == 250.0
    assert data["image_sizes"] == [[240, 180], [240, 180]]
    assert proc.returncode == (0 if data["status"] == "ok" else 1)
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("name, message", [
    ("missing", "Error: image not found"),
    ("folder", "Error: expected an image file but got a folder"),
    ("corrupt", "Error: cannot decode image"),
    ("empty", "Error: image file is empty"),
    ("junk", "Error: cannot decode image"),
])
def test_bad_images(images, name, message):
    path = images["folder"] / "missing.png" if name == "missing" else images[name]
    assert_user_error(run(path, images["plane1"], "--prune", "never"), message)


def test_one_argument(images):
    proc = run(images["plane0"])
    assert proc.returncode == 2 and "Missing argument" in proc.stderr and "Traceback" not in proc.stderr


def test_too_few_keypoints_still_writes_json(images, tmp_path):
    out_json = tmp_path / "few.json"
    proc = run(images["blank"], images["plane1"], "--prune", "never", "--json", out_json)
    assert_user_error(proc, "Error: too few keypoints in image 0 (0 < 8)", code=1)
    assert json.loads(out_json.read_text())["status"] == "too few keypoints in image 0 (0 < 8)"


def test_too_few_matches_still_writes_json(images, tmp_path):
    out_json = tmp_path / "nomatch.json"
    proc = run(images["noise0"], images["noise1"], "--prune", "never", "--max-keypoints", "10", "--ratio", "0.6",
               "--mutual", "--json", out_json, "--draw", tmp_path / "nomatch.png")
    assert_user_error(proc, "Error: too few matches (", code=1)
    assert json.loads(out_json.read_text())["status"].startswith("too few matches")
    assert (tmp_path / "nomatch.png").is_file()


@pytest.mark.parametrize("args, message", [
    (["--K1", "800,800,320"], "Error: --K1 must be 'fx,fy,cx,cy'"),
    (["--K2", "a,b,c,d"], "Error: --K2 must be 'fx,fy,cx,cy'"),
    (["--estimator", "none", "--prune", "never"], "Error: --estimator none"),
    (["--draw", "out.xyz", "--prune", "never"], "Error: --draw"),
    (["--ratio", "1.5", "--prune", "never"], "Error: --ratio"),
    (["--weights", "does-not-exist.pt"], "Error: weights file not found"),
    (["--sift-max-size", "-1", "--prune", "never"], "Invalid value for '--sift-max-size'"),
    (["--sift-contrast", "0", "--prune", "never"], "Error: --sift-contrast must be positive"),
    (["--sift-keep", "biggest", "--prune", "never"], "Invalid value for '--sift-keep'"),
])
def test_bad_options(images, args, message):
    assert_user_error(run(images["plane0"], images["plane1"], *args, cwd=images["folder"]), message)


def test_corrupt_weights(images):
    assert_user_error(run(images["plane0"], images["plane1"], "--weights", images["junk"]),
                      "Error: cannot read weights")


def test_cuda_without_cuda(images):
    import torch

    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    assert_user_error(run(images["plane0"], images["plane1"], "--device", "cuda"), "Error: --device cuda")


@pytest.mark.slow
def test_pruned_run_with_random_tiny_weights(images, tmp_path):
    """End to end through SFMambaNet (untrained, tiny) and its own model (--estimator none)."""
    import torch

    from sfmcli.model.config import variant_config
    from sfmcli.model.sfmambanet import SFMambaNet
    from sfmcli.pruner import save_checkpoint

    torch.manual_seed(0)
    cfg = variant_config("full", dim=16, fourier_dim=8, num_clusters=8, knn=6, resnet_blocks=1)
    save_checkpoint(tmp_path / "tiny.pt", SFMambaNet(cfg), "full")
    out_json = tmp_path / "p.json"
    proc = run(images["plane0"], images["plane1"], "--weights", tmp_path / "tiny.pt", "--geometry",
               "homography", "--estimator", "none", "--device", "cpu", "--json", out_json)
    assert proc.returncode in (0, 1) and "Traceback" not in proc.stderr, proc.stderr
    data = json.loads(out_json.read_text())
    assert len(data["prob"]) == data["num_matches"] and data["num_pruned_kept"] >= 16
    assert "pruning" in data["timings_ms"] and "pruner_load" in data["timings_ms"]


def test_sacre_coeur_demo_pair(tmp_path):
    pair = [DATA / "pairs" / "sacre_coeur1.jpg", DATA / "pairs" / "sacre_coeur2.jpg"]
    if not all(p.is_file() for p in pair):
        pytest.skip(f"development data not found at {DATA}")
    proc = run(*pair, "--prune", "never", "--max-size", "640", "--json", tmp_path / "sc.json")
    data = json.loads((tmp_path / "sc.json").read_text())
    assert proc.returncode == (0 if data["status"] == "ok" else 1) and "Traceback" not in proc.stderr
    assert data["num_keypoints"][0] > 500 and data["num_matches"] > 8
