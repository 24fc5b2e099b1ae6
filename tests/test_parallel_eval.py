"""Parallel benchmarks: the same figures with one worker and with two, one pruner forward per pair shared by the
network methods, and errors from a worker reaching the command line."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from sfmcli.errors import InputError
from sfmcli.evaluation.cache import FeatureCache
from sfmcli.evaluation.hpatches import evaluate_hpatches
from sfmcli.evaluation.methods import MethodRunner, parse_methods, parse_weights
from sfmcli.evaluation.parallel import available_cpus, resolve_workers
from sfmcli.evaluation.pose import evaluate_h5, evaluate_pairs
from sfmcli.pipeline import MatchConfig
from tests.test_hpatches_eval import write_sequence
from tests.test_pose_eval import exact_pairs as exact_pairs  # noqa: F401 - the shared fixture
from tests.test_pose_eval import write_h5

SCENE = Path(__file__).resolve().parents[1] / "examples" / "scene"
NETWORK = "baseline,baseline+magsac,baseline+poselib"


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory) -> Path:
    """A small untrained baseline checkpoint (fast forwards; its decisions need not be good, only repeatable)."""
    import torch

    from sfmcli.model import SFMambaNet, variant_config
    from sfmcli.pruner import save_checkpoint

    torch.manual_seed(0)  # the same weights every run
    path = tmp_path_factory.mktemp("weights") / "tiny.pt"
    save_checkpoint(path, SFMambaNet(variant_config("baseline", dim=16, fourier_dim=8, num_clusters=8, knn=6,
                                                    resnet_blocks=1)), "baseline")
    return path


def pose_eval(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sfmcli", "pose-eval", *args], capture_output=True, text=True,
                          timeout=600)


def without_times(json_path: Path, csv_path: Path) -> tuple[dict, list[list[str]]]:
    """The JSON summary and CSV rows of a run with the time columns removed (the only ones that may differ)."""
    data = json.loads(json_path.read_text())
    for summary in data["methods"].values():
        summary.pop("time_ms")
    rows = list(csv.reader(csv_path.open()))
    col = rows[0].index("time_ms")
    return data, [r[:col] + r[col + 1:] for r in rows]


def test_pose_eval_figures_do_not_depend_on_workers(tmp_path, tiny_weights):
    outputs = []
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        res = pose_eval("--pairs", str(SCENE / "pairs_with_gt.txt"), "--limit", "4", "--no-cache",
                        "--methods", f"poselib,magsac,{NETWORK}", "--weights", f"baseline={tiny_weights}",
                        "--workers", str(workers), "--json", str(out / "p.json"), "--csv", str(out / "p.csv"))
        assert res.returncode == 0, res.stderr
        outputs.append(without_times(out / "p.json", out / "p.csv"))
    (json1, rows1), (json2, rows2) = outputs
    assert json1["pairs"] == 4 and list(json1["methods"]) == ["poselib", "magsac", *NETWORK.split(",")]
    assert json1 == json2
    assert len(rows1) == 1 + 5 * 4 and rows1 == rows2  # in input order, to the last digit
    pairs = [r[0] for r in rows1[1:5]]
    expected = [" ".join(line.split()[:2]) for line in (SCENE / "pairs_with_gt.txt").read_text().splitlines()[:4]]
    assert pairs == expected


def test_hpatches_figures_do_not_depend_on_workers(tmp_path, tiny_weights):
    for i, name in enumerate(("i_one", "v_two")):
        write_sequence(tmp_path / "hp", name, seed=i)
    from sfmcli.datasets.hpatches import load_hpatches

    pairs = load_hpatches(tmp_path / "hp")
    methods = parse_methods(f"magsac,{NETWORK}", parse_weights([f"baseline={tiny_weights}"]))
    config = MatchConfig(geometry="homography", ratio=1.0, threshold_px=3.0, max_keypoints=1000, device="cpu")
    reports = []
    for workers in (1, 2):
        cache = FeatureCache(tmp_path / f"cache{workers}", config.max_keypoints)
        reports.append(evaluate_hpatches(pairs, methods, MethodRunner(config), cache, workers=workers))
        assert (cache.misses, cache.hits) == (12, 0)  # each image once, also when two workers needed it
    one, two = reports
    assert one.to_json()["pairs"] == len(pairs) == 10
    for m in methods:
        assert [(o.pair.image1, o.error, o.status, o.matches, o.inliers) for o in one.outcomes[m.name]] == \
               [(o.pair.image1, o.error, o.status, o.matches, o.inliers) for o in two.outcomes[m.name]]
    assert [o.pair.image1 for o in two.outcomes["magsac"]] == [p.image1 for p in pairs]


def test_network_methods_share_one_forward_per_pair(tmp_path, tiny_weights):
    h5 = write_h5(tmp_path / "d.h5", pairs=3)
    weights = parse_weights([f"baseline={tiny_weights}"])
    config = MatchConfig(device="cpu", confidence=0.99999)
    shared = MethodRunner(config)
    report = evaluate_h5(h5, parse_methods(NETWORK, weights), shared)
    (pruner,) = shared._pruners.values()
    assert pruner.forwards == 3  # one per pair for the three methods
    assert not pruner._last[4].prob.flags.writeable
    for name in NETWORK.split(","):  # each method alone, with its own forwards, gives the same outcomes
        alone = evaluate_h5(h5, parse_methods(name, weights), MethodRunner(config))
        assert [(o.err_R, o.err_t, o.status, o.counts) for o in alone.outcomes[name]] == \
               [(o.err_R, o.err_t, o.status, o.counts) for o in report.outcomes[name]]
    # a reused forward counts in the time of every method that used it
    network_ms = report.summary("baseline")["time_ms"]
    assert report.summary("baseline+magsac")["time_ms"] > 0.5 * network_ms


def test_methods_of_a_pair_share_its_nn_matches(exact_pairs, monkeypatch):  # noqa: F811
    import sfmcli.evaluation.methods as methods_module

    pairs_file, images, cache = exact_pairs
    names = "ransac,magsac,poselib,gms+magsac"
    config = MatchConfig(confidence=0.99999)
    alone = {n: evaluate_pairs(pairs_file, images, parse_methods(n), MethodRunner(config), cache).outcomes[n]
             for n in names.split(",")}
    calls = []
    real = methods_module.match_nn
    monkeypatch.setattr(methods_module, "match_nn", lambda *a, **k: calls.append(1) or real(*a, **k))
    together = evaluate_pairs(pairs_file, images, parse_methods(names), MethodRunner(config), cache)
    assert len(calls) == 3  # once per pair for the four methods
    for name, outcomes in alone.items():
        assert [(o.err_R, o.err_t, o.status, o.counts) for o in outcomes] == \
               [(o.err_R, o.err_t, o.status, o.counts) for o in together.outcomes[name]]


def test_worker_counts_and_errors(tmp_path):
    assert resolve_workers(None, 1000) == available_cpus()
    assert resolve_workers(8, 3) == 3 and resolve_workers(None, 0) == 1
    with pytest.raises(InputError, match="--workers must be at least 1"):
        resolve_workers(0, 5)
    res = pose_eval("--hdf5", str(write_h5(tmp_path / "d.h5", pairs=2)), "--methods", "magsac", "--workers", "0")
    assert res.returncode == 2
    (line,) = res.stderr.strip().splitlines()
    assert line == "Error: --workers must be at least 1, got 0"


def test_an_error_in_a_worker_is_one_error_line(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for name in ("0000.png", "0001.png", "0002.png"):
        (images / name).write_bytes((SCENE / "images" / name).read_bytes())
    (images / "0003.png").write_bytes(b"not a png")
    lines = (SCENE / "pairs_with_gt.txt").read_text().splitlines()
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("\n".join(line for line in lines if "0004" not in line) + "\n")
    res = pose_eval("--pairs", str(pairs), "--images", str(images), "--no-cache", "--methods", "magsac",
                    "--workers", "2")
    assert res.returncode == 2, res.stderr
    (line,) = res.stderr.strip().splitlines()
    assert line.startswith("Error: cannot decode image") and "0003.png" in line, line
