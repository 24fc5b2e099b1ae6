"""Tests for sfmcli.datasets: pairs_with_gt reader/writer and the OANet-layout HDF5 reader/writer."""

from __future__ import annotations

import pickle
from pathlib import Path

import h5py
import numpy as np
import pytest

from sfmcli.datasets.oanet_h5 import GROUPS, OANetH5, OANetH5Writer
from sfmcli.datasets.pairs import PairGT, read_pairs, relative_pose, write_pairs
from sfmcli.errors import InputError

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])


def rotation(angle_deg: float) -> np.ndarray:
    a = np.radians(angle_deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def test_pairs_roundtrip_and_relative_pose(tmp_path):
    R0, t0, R1, t1 = rotation(10), np.array([0.1, 0, 1]), rotation(-5), np.array([1.0, 0.2, 0])
    T = relative_pose(R0, t0, R1, t1)
    X = np.array([0.3, -0.2, 4.0])
    np.testing.assert_allclose(T[:3, :3] @ (R0 @ X + t0) + T[:3, 3], R1 @ X + t1)
    pairs = [PairGT("a.png", "b.png", 0, 1, K, 2 * K - np.diag([0, 0, 1]), T)]
    write_pairs(tmp_path / "p.txt", pairs)
    back = read_pairs(tmp_path / "p.txt")
    assert len(back) == 1 and back[0].name0 == "a.png" and back[0].rot1 == 1
    np.testing.assert_allclose(back[0].T_0to1, T, atol=1e-9)
    np.testing.assert_allclose(back[0].K1, pairs[0].K1)
    np.testing.assert_allclose(back[0].R, T[:3, :3], atol=1e-9)


def test_pairs_errors_name_file_and_line(tmp_path):
    good = PairGT("a.png", "b.png", 0, 0, K, K, np.eye(4)).to_line()
    cases = {
        "a.png b.png 0 0 1 2 3": "expected 38 fields",
        good.replace(" 0 0 ", " 0 x ", 1): "rot0/rot1 must be integers",
        good.replace(" 0 0 ", " 0 5 ", 1): "0-3 quarter turns",
        good.rsplit(" ", 1)[0] + " nan": "finite",
        good.rsplit(" ", 1)[0] + " 2": "last row of T_0to1",
        good.rsplit(" ", 1)[0] + " abc": "non-numeric",
    }
    for i, (line, message) in enumerate(cases.items()):
        path = tmp_path / f"p{i}.txt"
        path.write_text(f"# comment\n{good}\n\n{line}\n")
        with pytest.raises(InputError, match=message) as info:
            read_pairs(path)
        assert f"{path}:4" in str(info.value) and "\n" not in str(info.value)
    bad_rot = tmp_path / "rot.txt"
    T = np.eye(4)
    T[0, 0] = 2
    bad_rot.write_text(PairGT("a", "b", 0, 0, K, K, T).to_line() + "\n")
    with pytest.raises(InputError, match="not a rotation"):
        read_pairs(bad_rot)
    with pytest.raises(InputError, match="not found"):
        read_pairs(tmp_path / "missing.txt")
    (tmp_path / "empty.txt").write_text("# nothing\n")
    with pytest.raises(InputError, match="no pairs"):
        read_pairs(tmp_path / "empty.txt")
    names = tmp_path / "names.txt"
    names.write_text("a.png b.png\nc.png d.png 1 0\n")
    loose = read_pairs(names, require_gt=False)
    assert loose[0].T_0to1 is None and loose[1].rot0 == 1
    with pytest.raises(InputError, match=f"{names}:1"):
        read_pairs(names)


def test_pairs_reads_fountain():
    path = DATA / "fountain-P11" / "pairs_with_gt.txt"
    if not path.exists():
        pytest.skip(f"development data not available ({path})")
    pairs = read_pairs(path)
    assert len(pairs) == 40 and pairs[0].K0[0, 0] > 900
    for p in pairs:
        np.testing.assert_allclose(p.R @ p.R.T, np.eye(3), atol=1e-5)


def fake_pair(rng: np.random.Generator, n: int) -> dict:
    return {"xs": rng.normal(size=(n, 4)), "ys": rng.uniform(0, 1e-3, n), "R": rotation(rng.uniform(0, 30)),
            "t": rng.normal(size=3), "ratios": rng.uniform(0, 1, n), "mutuals": rng.integers(0, 2, n),
            "K0": K, "K1": K * [[1.1], [1.1], [1]]}


def test_oanet_writer_reader_roundtrip_and_resume(tmp_path):
    path = tmp_path / "d.h5"
    rng = np.random.default_rng(0)
    written = [fake_pair(rng, n) for n in (50, 80, 30)]
    with OANetH5Writer(path) as w:
        assert [w.append(**p) for p in written[:2]] == [0, 1]
    with OANetH5Writer(path) as w:  # resumes at the next index
        assert len(w) == 2 and w.append(**written[2]) == 2
    with h5py.File(path, "r") as f:  # exactly the OANet layout
        assert set(f.keys()) == set(GROUPS)
        assert f["xs"]["1"].shape == (1, 80, 4) and f["xs"]["1"].dtype == np.float32
        assert f["ys"]["1"].shape == (80, 1) and f["ts"]["1"].shape == (3, 1) and f["Rs"]["1"].shape == (3, 3)
        assert f["ratios"]["1"].shape == (80, 1) and f["mutuals"]["1"].shape == (80, 1)
        assert f["cx1s"]["1"].shape == (1,) and f["f2s"]["1"].shape == (2,)
    with OANetH5(path) as ds:
        assert len(ds) == 3
        for i, p in enumerate(written):
            item = ds[i]
            np.testing.assert_allclose(item["xs"], p["xs"], rtol=1e-6)
            assert item["xs"].dtype == np.float32 and item["ys"].shape == (len(p["xs"]),)
            np.testing.assert_allclose(item["ys"], p["ys"], rtol=1e-6)
            np.testing.assert_allclose(item["R"], p["R"])
            np.testing.assert_allclose(item["t"], p["t"] / np.linalg.norm(p["t"]))
            np.testing.assert_allclose(item["mutuals"], p["mutuals"])
            np.testing.assert_allclose(item["K0"], p["K0"])
            np.testing.assert_allclose(item["K1"], p["K1"])
        np.testing.assert_allclose(ds[-1]["xs"], ds[2]["xs"])
        with pytest.raises(IndexError):
            ds[3]
        clone = pickle.loads(pickle.dumps(ds))  # DataLoader workers get a copy without the handle
        np.testing.assert_allclose(clone[1]["xs"], ds[1]["xs"])
        clone.close()


def test_oanet_writer_drops_partial_pair(tmp_path):
    path = tmp_path / "d.h5"
    rng = np.random.default_rng(1)
    with OANetH5Writer(path) as w:
        w.append(**fake_pair(rng, 20))
    with h5py.File(path, "a") as f:  # an interrupted append: only some groups written
        f["xs"].create_dataset("1", data=np.zeros((1, 5, 4), np.float32))
        f["ys"].create_dataset("1", data=np.zeros((5, 1), np.float32))
    with OANetH5Writer(path) as w:
        assert len(w) == 1
        assert w.append(**fake_pair(rng, 7)) == 1
    with OANetH5(path) as ds:
        assert len(ds) == 2 and ds[1]["xs"].shape == (7, 4)


def test_oanet_reader_variants_and_errors(tmp_path):
    path = tmp_path / "plain.h5"
    with h5py.File(path, "w") as f:  # OANet's own dumps: no side info, a single focal length
        for g, v in {"xs": np.zeros((1, 6, 4)), "ys": np.zeros((6, 2)), "Rs": np.eye(3), "ts": np.ones((3, 1)),
                     "cx1s": [10.0], "cy1s": [20.0], "f1s": [300.0], "cx2s": [1.0], "cy2s": [2.0],
                     "f2s": [400.0, 410.0]}.items():
            f.create_group(g).create_dataset("0", data=np.asarray(v))
    with OANetH5(path) as ds:
        item = ds[0]
        assert item["ys"].shape == (6,) and np.all(item["ratios"] == 1) and np.all(item["mutuals"] == 0)
        np.testing.assert_allclose(item["K0"], [[300, 0, 10], [0, 300, 20], [0, 0, 1]])
        np.testing.assert_allclose(item["K1"], [[400, 0, 1], [0, 410, 2], [0, 0, 1]])
    with pytest.raises(InputError, match="not found"):
        OANetH5(tmp_path / "missing.h5")
    (tmp_path / "junk.h5").write_bytes(b"junk")
    with pytest.raises(InputError, match="junk.h5"):
        OANetH5(tmp_path / "junk.h5")
    with pytest.raises(InputError, match="junk.h5"):
        OANetH5Writer(tmp_path / "junk.h5")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.create_group("xs")
    with pytest.raises(InputError, match="missing groups"):
        OANetH5(tmp_path / "other.h5")
