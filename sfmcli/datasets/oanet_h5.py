"""OANet-layout HDF5 files of correspondence sets with ground truth (reader and resumable writer).

Layout: top-level groups `xs, ys, Rs, ts, ratios, mutuals, cx1s, cy1s, f1s, cx2s, cy2s, f2s`, each holding one
dataset per pair named "0", "1", ...: xs (1,N,4) float32 normalised coordinates [x0n, y0n, x1n, y1n], ys (N,1)
squared symmetric epipolar distance under the ground truth, Rs (3,3), ts (3,1) unit norm, ratios (N,1)
ratio-test values, mutuals (N,1) 0/1, cx*/cy* (1,) principal point in pixels, f*s (2,) [fx, fy] (or (1,)).
sfmcli's extension, optional (`SIDE_GROUPS`): angles (N,1) the keypoints' SIFT orientation difference (image 1 less
image 0, degrees in [-180, 180)) and log_scales (N,1) the log of their size ratio (image 1 over image 0).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from sfmcli.errors import InputError

GROUPS = ("xs", "ys", "Rs", "ts", "ratios", "mutuals", "cx1s", "cy1s", "f1s", "cx2s", "cy2s", "f2s")
SIDE_GROUPS = ("angles", "log_scales")  # optional: written by `dataset from-model`, zeros when absent


def _K(f: np.ndarray, cx: np.ndarray, cy: np.ndarray) -> np.ndarray:
    """Intrinsics (3,3) from stored f ((2,) [fx, fy] or (1,)) and principal point."""
    f = np.ravel(f).astype(np.float64)
    fx, fy = (f[0], f[0]) if f.size == 1 else (f[0], f[1])
    return np.array([[fx, 0.0, float(np.ravel(cx)[0])], [0.0, fy, float(np.ravel(cy)[0])], [0.0, 0.0, 1.0]])


def _column(x: np.ndarray) -> np.ndarray:
    """(N,), (N,1) or (N,k) -> (N,) float32 (first column)."""
    x = np.asarray(x)
    return (x.reshape(len(x), -1)[:, 0] if x.ndim > 1 else x).astype(np.float32)


class OANetH5:
    """Random access to the pairs of an OANet-layout file; `ds[i]` is a dict with `xs` (N,4) float32, `ys`
    (N,) float32, `R` (3,3), `t` (3,), `ratios` (N,), `mutuals` (N,), `angles` (N,), `log_scales` (N,) (zeros when
    the file has none: `has_keypoint_geometry`), `K0`, `K1` (3,3) float64.

    The HDF5 handle is opened lazily and re-opened after a fork, so the object can be shared with
    DataLoader workers.
    """

    def __init__(self, path: str | os.PathLike):
        import h5py

        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(f"dataset file not found: {self.path}")
        try:
            with h5py.File(self.path, "r") as f:
                missing = [g for g in ("xs", "ys", "Rs", "ts") if g not in f]
                if missing:
                    raise InputError(f"{self.path} is not an OANet-layout file (missing groups: "
                                     f"{', '.join(missing)})")
                self._length = len(f["xs"])
                self._side = all(g in f for g in ("ratios", "mutuals"))
                self._calib = all(g in f for g in GROUPS[6:])
                self.has_keypoint_geometry = all(g in f and len(f[g]) == self._length for g in SIDE_GROUPS)
        except OSError as exc:
            raise InputError(f"cannot open HDF5 file {self.path}: {exc}") from None
        self._file = None
        self._pid = None

    def __len__(self) -> int:
        return self._length

    def _handle(self):
        import h5py

        if self._file is None or self._pid != os.getpid():
            self._file = h5py.File(self.path, "r")
            self._pid = os.getpid()
        return self._file

    def __getitem__(self, index: int) -> dict:
        if not -self._length <= index < self._length:
            raise IndexError(f"pair {index} out of range (file has {self._length})")
        key = str(index % self._length)
        try:
            item = self._read(self._handle(), key)
        except (KeyError, ValueError, TypeError, IndexError, OSError) as exc:
            raise InputError(f"{self.path}: pair {key} is missing or malformed ({exc})") from None
        bad = [k for k, v in item.items() if not np.all(np.isfinite(v))]
        if bad:
            raise InputError(f"{self.path}: pair {key} holds non-finite values in {', '.join(bad)}")
        return item

    def _read(self, f, key: str) -> dict:
        """Pair `key` of the open file `f` (KeyError / ValueError when missing or of the wrong shape)."""
        xs = np.asarray(f["xs"][key], np.float32).reshape(-1, 4)
        n = len(xs)
        item = {
            "xs": xs,
            "ys": _column(f["ys"][key]),
            "R": np.asarray(f["Rs"][key], np.float64).reshape(3, 3),
            "t": np.asarray(f["ts"][key], np.float64).reshape(3),
            "ratios": _column(f["ratios"][key]) if self._side else np.ones(n, np.float32),
            "mutuals": _column(f["mutuals"][key]) if self._side else np.zeros(n, np.float32),
        }
        for g in SIDE_GROUPS:
            item[g] = _column(f[g][key]) if self.has_keypoint_geometry else np.zeros(n, np.float32)
        if any(len(item[k]) != n for k in ("ys", "ratios", "mutuals", *SIDE_GROUPS)):
            raise ValueError(f"{n} correspondences in xs, but ys, ratios, mutuals, angles and log_scales do not all "
                             f"have {n}")
        if self._calib:
            item["K0"] = _K(f["f1s"][key][()], f["cx1s"][key][()], f["cy1s"][key][()])
            item["K1"] = _K(f["f2s"][key][()], f["cx2s"][key][()], f["cy2s"][key][()])
        else:
            item["K0"] = item["K1"] = np.eye(3)
        return item

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> OANetH5:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_file"] = None
        return state


class OANetH5Writer:
    """Appends pairs to an OANet-layout file; opening an existing file continues at the next index.

    Pairs that were only partly written (an interrupted run) are removed on open, and the file is flushed
    after every pair, so an interrupted run can simply be started again. Use as a context manager.
    """

    def __init__(self, path: str | os.PathLike):
        import h5py

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            if not self.path.exists():  # created complete beside and renamed: a kill never leaves a truncated file
                tmp = self.path.with_name(f".{self.path.name}.new")
                with h5py.File(tmp, "w") as f:
                    for g in GROUPS:
                        f.create_group(g)
                os.replace(tmp, self.path)
            self._file = h5py.File(self.path, "a")
        except OSError as exc:
            raise InputError(f"cannot open {self.path} for appending (not an HDF5 file or corrupt?): "
                             f"{exc}") from None
        for g in GROUPS:
            self._file.require_group(g)
        self._groups = GROUPS + tuple(g for g in SIDE_GROUPS if g in self._file)
        counts = {g: len(self._file[g]) for g in self._groups}
        self._next = min(counts.values())
        for g in self._groups:  # drop any entries of a partly written last pair
            for key in [k for k in self._file[g] if int(k) >= self._next]:
                del self._file[g][key]
        self._file.flush()

    def __len__(self) -> int:
        return self._next

    @property
    def attrs(self):
        """The file's root HDF5 attributes (for generator bookkeeping such as seeds; not part of the layout)."""
        return self._file.attrs

    def append(self, xs: np.ndarray, ys: np.ndarray, R: np.ndarray, t: np.ndarray, ratios: np.ndarray,
               mutuals: np.ndarray, K0: np.ndarray, K1: np.ndarray, angles: np.ndarray | None = None,
               log_scales: np.ndarray | None = None) -> int:
        """Write one pair: xs (N,4) normalised coords, ys (N,) epipolar distances, R (3,3), t (3,) (stored
        unit norm), ratios (N,), mutuals (N,), K0/K1 (3,3), and optionally the keypoints' orientation difference
        `angles` (N,) and `log_scales` (N,) (every pair of a file or none). Returns the pair's index."""
        xs = np.asarray(xs, np.float32).reshape(-1, 4)
        n = len(xs)
        t = np.asarray(t, np.float64).reshape(3, 1)
        t = t / max(np.linalg.norm(t), 1e-12)
        K0, K1 = np.asarray(K0, np.float64), np.asarray(K1, np.float64)
        values = {
            "xs": xs[None], "ys": np.asarray(ys, np.float32).reshape(n, 1),
            "Rs": np.asarray(R, np.float64).reshape(3, 3), "ts": t,
            "ratios": np.asarray(ratios, np.float32).reshape(n, 1),
            "mutuals": np.asarray(mutuals, np.float32).reshape(n, 1),
            "cx1s": np.array([K0[0, 2]]), "cy1s": np.array([K0[1, 2]]), "f1s": np.array([K0[0, 0], K0[1, 1]]),
            "cx2s": np.array([K1[0, 2]]), "cy2s": np.array([K1[1, 2]]), "f2s": np.array([K1[0, 0], K1[1, 1]]),
        }
        side = {"angles": angles, "log_scales": log_scales}
        if any(v is not None for v in side.values()):
            if self._next and "angles" not in self._groups:
                raise ValueError("this file's earlier pairs have no angles / log_scales")
            for g, v in side.items():
                values[g] = np.asarray(v, np.float32).reshape(n, 1)
                self._file.require_group(g)
            self._groups = GROUPS + SIDE_GROUPS
        elif "angles" in self._groups:
            raise ValueError("this file's earlier pairs have angles / log_scales: give them for every pair")
        key = str(self._next)
        for g in self._groups:
            self._file[g].create_dataset(key, data=values[g])
        self._file.flush()
        self._next += 1
        return self._next - 1

    def flush(self) -> None:
        """Write the attributes and pairs so far to disk (append does this after every pair)."""
        self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> OANetH5Writer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
