"""Fuzzed inputs: every reader a user feeds (images, pairs files, HPatches folders and H files, cameras.txt,
OANet HDF5 files, COLMAP models, weights, --K strings) either works or raises the project's one-line error
naming the file (and line, where there is one); never another exception. Generated with hypothesis
(derandomised, so CI sees the same inputs every run); a few CLI runs check the `Error:` line, exit code 2 and
that no output file is left."""

from __future__ import annotations

import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sfmcli.datasets.cameras import read_cameras
from sfmcli.datasets.hpatches import load_hpatches, read_homography
from sfmcli.datasets.oanet_h5 import GROUPS, OANetH5
from sfmcli.datasets.pairs import read_pairs
from sfmcli.errors import InputError, WeightsError
from sfmcli.features import extract_sift, load_image
from sfmcli.intrinsics import parse_K

FUZZ = settings(max_examples=60, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def expect_ok_or_error(fn, path: Path, error: type[Exception] = InputError, line: int | None = None):
    """fn() -> its value, or None when it raised `error` with a one-line message naming `path` (and
    `path:line` when the bad line is known); any other exception fails the test."""
    try:
        return fn()
    except error as exc:
        message = str(exc)
        assert "\n" not in message.strip(), message
        assert str(path) in message, message
        if line is not None:
            assert f"{path}:{line}" in message, message
        return None


# --- images --------------------------------------------------------------------------------------------

def _png_header(width: int, height: int, bit_depth: int = 8) -> bytes:
    """A PNG whose header claims width x height gray pixels, with almost no pixel data."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, bit_depth, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\x00" * 16)) + chunk(b"IEND", b""))


def _encoded(kind: str, rng: np.random.Generator) -> bytes:
    """A valid image file of `kind` (a textured 96x72 picture, or a special case)."""
    texture = cv2.GaussianBlur(rng.integers(0, 256, (72, 96, 3), dtype=np.uint8), (5, 5), 0)
    if kind == "cmyk":
        import io

        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(texture).convert("CMYK").save(buf, "JPEG")
        return buf.getvalue()
    image = {"1x1": texture[:1, :1], "gray": texture[..., 0], "16bit": texture[..., 0].astype(np.uint16) * 257}.get(
        kind, texture)
    ext = {"jpg": ".jpg", "ppm": ".ppm"}.get(kind, ".png")
    ok, data = cv2.imencode(ext, image)
    assert ok
    return data.tobytes()


IMAGE_KINDS = ["png", "jpg", "ppm", "1x1", "gray", "16bit", "cmyk", "huge", "huge-16bit", "text"]


@FUZZ
@given(kind=st.sampled_from(IMAGE_KINDS), seed=st.integers(0, 2**16),
       cut=st.one_of(st.none(), st.floats(0, 1)), flips=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)),
                                                                 max_size=4),
       ext=st.sampled_from([".png", ".jpg", ".ppm", ".JPG", ".txt"]))
def test_images(tmp_path, kind, seed, cut, flips, ext):
    """Truncated, bit-flipped, wrongly named, 1x1, 16-bit, CMYK, gray, huge-header images: loaded (and SIFT
    runs on them) or an InputError naming the file."""
    rng = np.random.default_rng(seed)
    if kind.startswith("huge"):
        data = bytearray(_png_header(int(rng.integers(33000, 2**31 - 1)), int(rng.integers(33000, 2**31 - 1)),
                                     16 if kind.endswith("16bit") else 8))
    elif kind == "text":
        data = bytearray(b"not an image at all\n" * int(rng.integers(0, 5)))
    else:
        data = bytearray(_encoded(kind, rng))
    if cut is not None:
        data = data[:int(cut * len(data))]
    for where, value in flips:
        if data:
            data[min(int(where * len(data)), len(data) - 1)] = value
    path = tmp_path / f"image{ext}"
    path.write_bytes(bytes(data))
    loaded = expect_ok_or_error(lambda: load_image(path), path)
    if loaded is not None:
        assert loaded.image.dtype == np.uint8 and loaded.image.ndim == 2
        feats = extract_sift(loaded.image, 200)
        assert len(feats.keypoints) == len(feats.descriptors) <= 200


# --- text files: pairs, cameras, homographies, --K -----------------------------------------------------

TOKENS = ["a.png", "b.jpg", "0", "1", "3", "4", "-1", "1.5", "1e300", "nan", "inf", "-0", "x", "#", "0x10",
          "630.4", "\u00e9", "1,2"]


def _lines(number_of_fields: list[int]):
    """Lines of tokens, with field counts drawn from `number_of_fields` (and blank / comment lines)."""
    line = st.one_of(st.sampled_from(number_of_fields).flatmap(
        lambda n: st.lists(st.sampled_from(TOKENS), min_size=n, max_size=n).map(" ".join)),
        st.just(""), st.just("# comment"))
    return st.lists(line, max_size=6)


def _first_bad_line(lines: list[str], parse) -> int | None:
    """1-based number of the first non-blank, non-comment line that `parse(tokens)` rejects."""
    for number, text in enumerate(lines, start=1):
        tokens = text.split()
        if tokens and not tokens[0].startswith("#"):
            try:
                parse(tokens)
            except InputError:
                return number
    return None


def _valid_pair_line(rng: np.random.Generator) -> str:
    K = [500, 0, 320, 0, 500, 240, 0, 0, 1]
    R = cv2.Rodrigues(rng.normal(size=3) * 0.3)[0]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.normal(size=3)
    return " ".join(["a.png", "b.png", "0", "0"] + [f"{v:.10g}" for v in [*K, *K, *T.ravel()]])


@FUZZ
@given(lines=_lines([2, 4, 5, 38]), valid=st.integers(0, 2), seed=st.integers(0, 100),
       require_gt=st.booleans(), binary=st.booleans())
def test_pairs_files(tmp_path, lines, valid, seed, require_gt, binary):
    """Both formats (names only, and pairs_with_gt with K0, K1, T_0to1), with bad lines anywhere."""
    from sfmcli.datasets.pairs import _parse_line

    rng = np.random.default_rng(seed)
    lines = lines + [_valid_pair_line(rng) for _ in range(valid)]
    rng.shuffle(lines)
    path = tmp_path / "pairs.txt"
    path.write_bytes(b"\xff\xfe\x00bin" if binary else "\n".join(lines).encode())
    bad = None if binary else _first_bad_line(lines, lambda t: _parse_line(t, "", require_gt))
    pairs = expect_ok_or_error(lambda: read_pairs(path, require_gt=require_gt), path, line=bad)
    if pairs is not None:
        assert bad is None and pairs and all(isinstance(p.name0, str) for p in pairs)
        assert all(p.T_0to1 is None or np.all(np.isfinite(p.T_0to1)) for p in pairs)


@FUZZ
@given(lines=_lines([3, 19, 20]), valid=st.integers(0, 2), binary=st.booleans())
def test_cameras_files(tmp_path, lines, valid, binary):
    good = "c.png 500 500 320 240 1 0 0 0 1 0 0 0 1 0 0 0 640 480"
    lines = lines + [good] * valid
    path = tmp_path / "cameras.txt"
    path.write_bytes(b"\x80\x81" if binary else "\n".join(lines).encode())
    cams = expect_ok_or_error(lambda: read_cameras(path), path)
    if cams is not None:
        assert all(c.K[0, 0] > 0 and c.width > 0 and np.all(np.isfinite(c.R)) for c in cams.values())


@FUZZ
@given(text=st.one_of(st.text(max_size=80), _lines([1, 2, 3, 4]).map("\n".join),
                      st.just("1 0 0\n0 1 0\n0 0 1\n")))
def test_homography_files(tmp_path, text):
    path = tmp_path / "H_1_2"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    H = expect_ok_or_error(lambda: read_homography(path), path)
    if H is not None:
        assert H.shape == (3, 3) and np.all(np.isfinite(H))


@FUZZ
@given(layout=st.lists(st.tuples(st.sampled_from(["i_a", "v_b", "x_c", "i_d"]),
                                 st.sets(st.sampled_from(["1.ppm", "2.ppm", "3.png", "4.jpg", "5.ppm", "6.ppm",
                                                          "H_1_2", "H_1_3", "H_1_4", "H_1_5", "H_1_6"])),
                                 st.booleans()), max_size=3))
def test_hpatches_folders(tmp_path, layout):
    """Sequences with missing images or H files, broken H files, or no sequence at all."""
    import shutil

    root = tmp_path / "hp"
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir()
    for name, files, broken in layout:
        (root / name).mkdir(exist_ok=True)
        for f in files:
            (root / name / f).write_text("1 0 0\n0 1 x\n" if broken else "1 0 0\n0 1 0\n0 0 1\n")
    pairs = expect_ok_or_error(lambda: load_hpatches(root), root)
    if pairs is not None:
        assert len(pairs) % 5 == 0 and all(p.H.shape == (3, 3) for p in pairs)


@settings(max_examples=200, deadline=None, derandomize=True, database=None)
@given(text=st.one_of(st.text(max_size=40), st.lists(st.sampled_from(TOKENS + ["", " "]), max_size=6).map(",".join)))
def test_K_strings(text):
    try:
        K = parse_K(text, "--K1")
    except InputError as exc:
        assert "--K1" in str(exc) and "\n" not in str(exc)
    else:
        assert K.shape == (3, 3) and np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0


# --- OANet HDF5 ----------------------------------------------------------------------------------------

SHAPES = {"xs": [(1, 20, 4), (20, 4), (1, 20, 3), (0, 4)], "ys": [(20, 1), (20,), (19, 1), (3, 3)],
          "Rs": [(3, 3), (9,), (2, 2)], "ts": [(3, 1), (3,), (4,)], "ratios": [(20, 1), (5,)],
          "mutuals": [(20, 1), (20, 2)], "f1s": [(2,), (1,), (0,)], "f2s": [(2,), (1,)]}


@FUZZ
@given(spec=st.fixed_dictionaries({g: st.tuples(st.sampled_from(["ok", "missing", "shape", "nan", "text"]),
                                                st.integers(0, 3)) for g in GROUPS}), pairs=st.integers(0, 2))
def test_oanet_files(tmp_path, spec, pairs):
    """Missing groups or pairs, wrong shapes, NaN and strings where numbers belong."""
    path = tmp_path / "d.h5"
    with h5py.File(path, "w") as f:
        for g in GROUPS:
            mode, choice = spec[g]
            if mode == "missing" and choice == 0:
                continue
            grp = f.create_group(g)
            for i in range(pairs):
                if mode == "missing":
                    continue
                shapes = SHAPES.get(g, [(1,)])
                shape = shapes[choice % len(shapes)] if mode == "shape" else shapes[0]
                value = np.random.default_rng(i).normal(size=shape)
                if mode == "nan" and value.size:
                    value.flat[0] = np.nan
                grp.create_dataset(str(i), data="x" if mode == "text" else value)

    def read_all():
        with OANetH5(path) as ds:
            return [ds[i] for i in range(len(ds))]

    items = expect_ok_or_error(read_all, path)
    for item in items or []:
        assert item["xs"].shape[1] == 4 and item["R"].shape == (3, 3)
        assert all(np.all(np.isfinite(v)) for v in item.values())


# --- COLMAP models -------------------------------------------------------------------------------------

MODEL_TEXT = {
    "cameras.txt": "1 PINHOLE 64 48 50 50 32 24\n",
    "images.txt": "1 1 0 0 0 0 0 0 1 a.png\n10 10 1\n2 1 0 0 0 -1 0 0 1 b.png\n12 10 1\n",
    "points3D.txt": "1 0 0 5 255 255 255 0.5 1 0 2 0\n",
}


@FUZZ
@given(edits=st.lists(st.tuples(st.sampled_from(sorted(MODEL_TEXT)), st.sampled_from(["drop", "cut", "token"]),
                                st.floats(0, 1), st.sampled_from(TOKENS)), max_size=3), binary=st.booleans())
def test_colmap_models(tmp_path, edits, binary):
    """A small text model, or its binary form, with files dropped, truncated or with tokens replaced."""
    import shutil

    from sfmcli.datasets.from_model import load_model

    folder = tmp_path / "model"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir()
    files = dict(MODEL_TEXT)
    if binary:
        import pycolmap

        for name, text in files.items():
            (folder / name).write_text(text)
        rec = pycolmap.Reconstruction(folder)
        shutil.rmtree(folder)
        folder.mkdir()
        rec.write_binary(folder)
        files = {p.name: p.read_bytes() for p in folder.iterdir()}
    for name, op, where, token in edits:
        name = name.replace(".txt", ".bin") if binary else name
        data = files.get(name)
        if data is None:
            continue
        if op == "drop":
            files.pop(name)
        elif op == "cut":
            files[name] = data[:int(where * len(data))]
        elif binary:
            pos = min(int(where * len(data)), len(data) - 1)
            files[name] = data[:pos] + bytes([ord(token[0]) % 256]) + data[pos + 1:]
        else:
            tokens = data.split(" ")
            tokens[min(int(where * len(tokens)), len(tokens) - 1)] = token
            files[name] = " ".join(tokens)
    for p in folder.iterdir():
        p.unlink()
    for name, data in files.items():
        (folder / name).write_bytes(data if isinstance(data, bytes) else data.encode())
    rec = expect_ok_or_error(lambda: load_model(folder), folder)
    if rec is not None:
        assert rec.num_images() >= 0


# --- weights -------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory) -> Path:
    import torch

    from sfmcli.model.config import SFMambaConfig
    from sfmcli.model.sfmambanet import SFMambaNet
    from sfmcli.pruner import save_checkpoint

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "tiny.pt"
    save_checkpoint(path, SFMambaNet(SFMambaConfig(dim=16, fourier_dim=8, num_clusters=8, knn=4, gate_freqs=9)),
                    "full")
    return path


@settings(max_examples=30, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(change=st.one_of(
    st.tuples(st.just("cut"), st.floats(0, 0.999)),
    st.tuples(st.just("config"), st.sampled_from(["dim", "knn", "num_clusters", "fourier_dim", "d_conv", "bogus"]),
              st.sampled_from([0, -4, 8, 32, "x", None, 2.5])),
    st.tuples(st.just("drop"), st.sampled_from(["config", "model", "format", "version", "variant"])),
    st.tuples(st.just("version"), st.sampled_from([0, 2, "1", None]))))
def test_weights(tmp_path, tiny_weights, change):
    """Truncated files, another config (wrong sizes, unknown keys, nonsense values), another version."""
    import torch

    from sfmcli.pruner import load_model

    path = tmp_path / "w.pt"
    data = tiny_weights.read_bytes()
    if change[0] == "cut":
        path.write_bytes(data[:int(change[1] * len(data))])
    else:
        path.write_bytes(data)
        ckpt = torch.load(path, weights_only=True)
        if change[0] == "config":
            ckpt["config"][change[1]] = change[2]
        elif change[0] == "drop":
            ckpt.pop(change[1])
        else:
            ckpt["version"] = change[1]
        torch.save(ckpt, path)
    loaded = expect_ok_or_error(lambda: load_model(path), path, error=WeightsError)
    if loaded is not None:
        assert loaded[0].cfg.dim > 0


# --- the CLI: one Error: line, exit code 2, no output file --------------------------------------------

def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sfmcli", *args], capture_output=True, text=True, timeout=120)


def test_cli_bad_inputs_are_one_error_line_and_leave_no_output(tmp_path):
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), cv2.GaussianBlur(np.random.default_rng(0).integers(0, 256, (120, 160), np.uint8),
                                            (5, 5), 0))
    (tmp_path / "huge.png").write_bytes(_png_header(100_000, 100_000))
    (tmp_path / "cut.png").write_bytes(good.read_bytes()[:200])
    (tmp_path / "pairs.txt").write_text("a.png b.png 0 0 1 2 3\n")
    (tmp_path / "cams.txt").write_text("# header\nc.png 500 500 320 240 1 0 0 0 1 0 0 0 1 0 0 nan 640 480\n")
    with h5py.File(tmp_path / "bad.h5", "w") as f:
        for g in ("xs", "ys", "Rs", "ts"):
            f.create_group(g).create_dataset("0", data=np.zeros((2, 2)))
    out = tmp_path / "out.json"
    cases = [
        (["match", str(tmp_path / "huge.png"), str(good), "--prune", "never", "--json", str(out)], "huge.png"),
        (["match", str(tmp_path / "cut.png"), str(good), "--prune", "never", "--json", str(out)], "cut.png"),
        (["match", str(good), str(good), "--K1", "500,500,nan,1", "--json", str(out)], "--K1"),
        (["pose-eval", "--pairs", str(tmp_path / "pairs.txt"), "--methods", "ransac", "--json", str(out)],
         f"{tmp_path / 'pairs.txt'}:1"),
        (["pose-eval", "--cameras", str(tmp_path / "cams.txt"), "--methods", "ransac", "--json", str(out)],
         f"{tmp_path / 'cams.txt'}:2"),
        (["pose-eval", "--hdf5", str(tmp_path / "bad.h5"), "--methods", "ransac", "--json", str(out)], "bad.h5"),
        (["match", str(good), str(good), "--weights", str(tmp_path / "pairs.txt"), "--json", str(out)],
         "pairs.txt"),
    ]
    for args, named in cases:
        res = _cli(*args)
        assert res.returncode == 2, (args, res.stderr)
        lines = res.stderr.strip().splitlines()
        assert lines[-1].startswith("Error: ") and named in lines[-1] and "Traceback" not in res.stderr, (args, lines)
        assert not out.exists(), args
