"""Many-pair matching shared by `match-pairs` and `colmap`.

Pieces, in pipeline order:
- `collect_images` lists image files (jpg, jpeg, png, ppm) under folders into `ImageEntry` (name relative to
  its folder, posix), skipping and reporting duplicate names;
- `make_pairs` builds the pair list: "exhaustive", "sequential:K" or an hloc pairs file (two names a line);
  `shard_pairs` keeps one contiguous block "i/n" of it;
- `WorkerPool` runs SIFT extraction (cached on disk by `sfmcli.evaluation.cache.FeatureCache`) and
  `sfmcli.pipeline.match_features` on every pair, in-process or in a spawn-started process pool whose workers
  use one torch / OpenCV thread each and load the pruner once;
- `PairJournal` checkpoints finished pairs (one atomically written npz per chunk) so a killed run resumes;
- hloc-style HDF5 files: features `/<name>/keypoints (N,2), descriptors (128,N), scores (N,), image_size (2,)`
  and matches `/<name0>/<name1>/matches0 (N0,) int32 (-1 = unmatched), matching_scores0 (N0,) float32`
  (names with "/" replaced by "-" in the pair key, as hloc's `names_to_pair`).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import shutil
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from sfmcli.errors import InputError
from sfmcli.evaluation.cache import FeatureCache
from sfmcli.features import Features
from sfmcli.io import atomic_write
from sfmcli.pipeline import MatchConfig, gate_applies, load_pruner, load_pruner_async

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".ppm")
JOURNAL_VERSION = 3
PAIRS_PER_WORKER = 16  # a worker process costs about 2 s of CPU to start (torch, the pruner), so small jobs use fewer

Pair = tuple[str, str]
Progress = Callable[[str, int, int], None]  # (stage, done, total)


@dataclass(frozen=True)
class ImageEntry:
    """One input image: `name` (relative posix path, unique in a run; the COLMAP / HDF5 image name) and
    `path` on disk."""

    name: str
    path: Path


@dataclass
class Skipped:
    """An input left out of the run and why (printed in the summary)."""

    name: str
    reason: str


def _walk(root: Path) -> Iterator[Path]:
    """Every path below `root`, into linked folders too (a folder of links to photo collections)."""
    for folder, _, names in os.walk(root, followlinks=True):
        yield from (Path(folder) / n for n in names)


def collect_images(inputs: Sequence[str | os.PathLike], recursive: bool = False) -> tuple[list[ImageEntry],
                                                                                          list[Skipped]]:
    """Image files given as folders (their jpg/jpeg/png/ppm files, sub-folders with `recursive`) or files.

    Names are relative to their folder (a file's name is its base name). A name seen twice keeps its first
    file; the others are returned as skipped. Raises InputError for a missing input or when no image is found.
    """
    entries: dict[str, ImageEntry] = {}
    skipped: list[Skipped] = []
    for item in inputs:
        root = Path(item)
        if not root.exists():
            raise InputError(f"image folder or file not found: {root}")
        if root.is_dir():
            files = sorted(p for p in (_walk(root) if recursive else root.iterdir())
                           if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))
            found = [(p.relative_to(root).as_posix(), p) for p in files]
        else:
            found = [(root.name, root)]
        for name, path in found:
            if name in entries:
                skipped.append(Skipped(name, f"duplicate image name ({path} ignored, using {entries[name].path})"))
            else:
                entries[name] = ImageEntry(name, path)
    if not entries:
        where = ", ".join(str(i) for i in inputs)
        raise InputError(f"no images ({', '.join(IMAGE_SUFFIXES)}) found in {where}"
                         + ("" if recursive else " (use --recursive for sub-folders)"))
    return sorted(entries.values(), key=lambda e: e.name), skipped


def exhaustive_pairs(names: Sequence[str]) -> list[Pair]:
    """Every pair (names[i], names[j]) with i < j."""
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]


def sequential_pairs(names: Sequence[str], overlap: int) -> list[Pair]:
    """Each image with its `overlap` successors in the given order."""
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1:i + 1 + overlap]]


def connected_groups(edges: Iterable[tuple], nodes: Iterable = ()) -> list[set]:
    """The connected groups of the graph of `edges` (union-find), plus each of `nodes` in no edge alone."""
    parent: dict = {n: n for n in nodes}

    def root(i):
        while parent.setdefault(i, i) != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in edges:
        parent[root(a)] = root(b)
    groups: dict = {}
    for i in list(parent):
        groups.setdefault(root(i), set()).add(i)
    return list(groups.values())


def unique_pairs(pairs: Iterable[Pair]) -> list[Pair]:
    """Pairs without self-pairs and without repeats (in either order), first occurrence kept."""
    seen: set[frozenset] = set()
    out = []
    for a, b in pairs:
        key = frozenset((a, b))
        if a != b and key not in seen:
            seen.add(key)
            out.append((a, b))
    return out


def make_pairs(spec: str, names: Sequence[str]) -> tuple[list[Pair], list[Skipped]]:
    """Pairs for `spec`: "exhaustive", "sequential:K" (K >= 1, in the order of `names`) or the path of an hloc
    pairs file (two names a line, '#' comments). Repeated and self pairs are dropped; pairs of a file naming
    an image not in `names` are dropped and returned as skipped (one entry per unknown image)."""
    from sfmcli.datasets.pairs import read_pairs

    if spec == "exhaustive":
        return exhaustive_pairs(names), []
    if spec.startswith("sequential"):
        _, _, k = spec.partition(":")
        if not k.isdigit() or int(k) < 1:
            raise InputError(f"--pairs sequential needs an overlap, e.g. sequential:5, got {spec!r}")
        return sequential_pairs(names, int(k)), []
    path = Path(spec)
    if not path.exists():
        raise InputError(f"--pairs must be 'exhaustive', 'sequential:K', 'retrieval:K', a pairs file or a union of "
                         f"them joined by '+'; not found: {spec}")
    known = set(names)
    pairs, unknown = [], {}
    for p in read_pairs(path, require_gt=False):
        missing = [n for n in (p.name0, p.name1) if n not in known]
        for n in missing:
            unknown.setdefault(n, Skipped(n, f"named in {path} but not among the readable input images"))
        if not missing:
            pairs.append((p.name0, p.name1))
    return unique_pairs(pairs), list(unknown.values())


def shard_pairs(pairs: Sequence[Pair], shard: str | None) -> list[Pair]:
    """The i-th of n contiguous, near-equal blocks of `pairs` for `shard` = "i/n" (0 <= i < n); all when None."""
    if shard is None:
        return list(pairs)
    i, _, n = shard.partition("/")
    if not (i.isdigit() and n.isdigit()) or not 0 <= int(i) < int(n):
        raise InputError(f"--shard must be i/n with 0 <= i < n, e.g. 0/4, got {shard!r}")
    bounds = np.linspace(0, len(pairs), int(n) + 1).round().astype(int)
    return list(pairs[bounds[int(i)]:bounds[int(i) + 1]])


@dataclass
class PairResult:
    """What a run keeps of one pair's `MatchResult`: `matches` (M,2) int32 putative matches, `scores` (M,)
    float32 (pruner inlier probability, or 1 - ratio without pruning), `kept` (M,) bool (pruner survivors;
    all True without pruning), `inliers` (M,) bool (final inliers), the `geometry` verified ("essential",
    "fundamental" or "homography"), the model matrices E / F / H (3,3), pose R (3,3), t (3,) (camera 0 ->
    camera 1) or None, `status` ("ok" or why not) and `timings_ms`."""

    name0: str
    name1: str
    status: str
    geometry: str
    matches: np.ndarray
    scores: np.ndarray
    kept: np.ndarray
    inliers: np.ndarray
    E: np.ndarray | None = None
    F: np.ndarray | None = None
    H: np.ndarray | None = None
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def num_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))

    @classmethod
    def from_match(cls, name0: str, name1: str, res) -> PairResult:
        """Keep the parts of `sfmcli.pipeline.MatchResult` `res` needed downstream."""
        m = len(res.matches)
        scores = (1.0 - np.asarray(res.ratio, np.float32)) if res.prob is None else res.prob
        kept = np.ones(m, bool) if res.pruned is None else np.asarray(res.pruned, bool)
        return cls(name0, name1, res.status, res.config.geometry, np.asarray(res.matches, np.int32).reshape(-1, 2),
                   np.asarray(scores, np.float32).reshape(-1), kept, np.asarray(res.inliers, bool),
                   res.E, res.F, res.H, res.R, None if res.t is None else np.ravel(res.t),
                   dict(res.timings_ms))

    def to_arrays(self, prefix: str) -> dict[str, np.ndarray]:
        """Flat arrays for an npz (keys start with `prefix`); None matrices are left out."""
        out = {f"{prefix}matches": self.matches, f"{prefix}scores": self.scores, f"{prefix}kept": self.kept,
               f"{prefix}inliers": self.inliers}
        for key in ("E", "F", "H", "R", "t"):
            value = getattr(self, key)
            if value is not None:
                out[prefix + key] = np.asarray(value, np.float64)
        return out

    @classmethod
    def from_arrays(cls, data, prefix: str, meta: dict) -> PairResult:
        """Inverse of `to_arrays` with `meta` = {"name0", "name1", "status", "geometry", "timings_ms"}."""
        mats = {k: data[prefix + k] if prefix + k in data else None for k in ("E", "F", "H", "R", "t")}
        return cls(meta["name0"], meta["name1"], meta["status"], meta["geometry"], data[prefix + "matches"],
                   data[prefix + "scores"], data[prefix + "kept"], data[prefix + "inliers"],
                   timings_ms=meta["timings_ms"], **mats)


def settings_digest(settings: dict) -> str:
    """Short stable hash of a JSON-serialisable settings dict."""
    return hashlib.sha1(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:16]


class PairJournal:
    """Checkpoint of finished pairs in `folder`: `settings.json` plus `chunk-<n>.npz` files, each written
    atomically, so a killed run loses at most the pairs not yet flushed."""

    def __init__(self, folder: str | os.PathLike, settings: dict):
        self.folder = Path(folder)
        self.settings = settings
        self._next = 0
        self.pairs: set[Pair] = set()  # the pairs the journal holds on disk

    def exists(self) -> bool:
        return (self.folder / "settings.json").is_file()

    def start(self, resume: bool) -> dict[Pair, PairResult]:
        """Open the journal: with `resume`, return the pairs it holds (InputError if it was written with other
        settings); otherwise (or when there is none) clear it and return {}."""
        if resume and self.exists():
            stored = json.loads((self.folder / "settings.json").read_text())
            if stored != json.loads(json.dumps(self.settings, default=str)):
                raise InputError(f"cannot resume from {self.folder}: it was written with other settings "
                                 "(use --overwrite to start again)")
            return self.load()
        self.clear()
        self.folder.mkdir(parents=True, exist_ok=True)
        with atomic_write(self.folder / "settings.json") as tmp:
            tmp.write_text(json.dumps(self.settings, sort_keys=True, default=str))
        return {}

    def load(self) -> dict[Pair, PairResult]:
        """All pairs of all chunks, keyed by (name0, name1)."""
        out: dict[Pair, PairResult] = {}
        chunks = sorted(self.folder.glob("chunk-*.npz"))
        for chunk in chunks:
            try:
                with np.load(chunk, allow_pickle=False) as data:
                    metas = json.loads(str(data["meta"]))
                    for i, meta in enumerate(metas):
                        res = PairResult.from_arrays(data, f"{i}_", meta)
                        out[(res.name0, res.name1)] = res
                        self.pairs.add((res.name0, res.name1))
            except (OSError, ValueError, KeyError) as exc:
                raise InputError(f"cannot resume: damaged journal chunk {chunk} ({exc}); "
                                 "use --overwrite to start again") from exc
        self._next = 1 + max((int(c.stem.split("-")[1]) for c in chunks), default=-1)
        return out

    def write(self, results: Sequence[PairResult]) -> None:
        """Append one chunk holding `results` (atomic)."""
        if not results:
            return
        arrays: dict[str, np.ndarray] = {}
        metas = []
        for i, res in enumerate(results):
            arrays.update(res.to_arrays(f"{i}_"))
            metas.append({"name0": res.name0, "name1": res.name1, "status": res.status,
                          "geometry": res.geometry, "timings_ms": res.timings_ms})
        arrays["meta"] = np.array(json.dumps(metas))
        with atomic_write(self.folder / f"chunk-{self._next:06d}.npz", suffix=".npz") as tmp:
            np.savez(tmp, **arrays)
        self._next += 1
        self.pairs.update((res.name0, res.name1) for res in results)

    def clear(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)
        self.pairs = set()


class StopRequested(Exception):
    """Raised by `WorkerPool.match` after `max_pairs` new pairs (a test hook simulating an interruption)."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C (or another KeyboardInterrupt) during `WorkerPool.match`, raised once every pair finished before
    it is in the journal; `kept` = the pairs the journal holds (earlier runs' included)."""

    def __init__(self, kept: int, where: Path | None):
        super().__init__(f"{kept} matched pairs are kept" + (f" in {where}" if where else ""))
        self.kept = kept


@contextlib.contextmanager
def signals_ignored() -> Iterator[None]:
    """Ignore SIGINT and SIGTERM for the block (in the main thread; elsewhere signals do not reach Python
    code), so that a second Ctrl-C cannot cut short the saving of finished work."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


# --- worker side (module-level so that spawned processes can import it) ---------------------------------

_WORKER: dict = {}


def _init_worker(config: MatchConfig, cache_dir: str | None, single_thread: bool) -> None:
    """Per-process state: the feature cache and, when pruning, the pruner (loaded once). A pool worker
    (`single_thread`) loads it first; in this process it loads in a background thread, so that extraction
    starts at once. A failure (e.g. missing weights) is kept and re-raised by every task (by the extraction
    tasks as soon as it happened), so that it reaches the main process. With the gate (and the default weights
    and device) the pruner loads only when a pair first needs it."""
    _WORKER.clear()
    lazy = gate_applies(config) and config.weights is None and config.device == "auto"
    try:
        if single_thread:  # a pool worker: one thread, and Ctrl-C is left to the main process
            import signal

            import cv2

            signal.signal(signal.SIGINT, signal.SIG_IGN)
            cv2.setNumThreads(1)
            if config.prune and not lazy:
                import torch

                torch.set_num_threads(1)
        _WORKER["config"] = config
        _WORKER["cache"] = FeatureCache.for_config(cache_dir, config, memory=32)
        if not config.prune:
            pruner: Future = Future()
            pruner.set_result(None)
        elif lazy:  # loaded (torch imported) by the first pair whose gate opens
            pruner = Future()
            pruner.set_result(_lazy_pruner(config, single_thread))
        elif single_thread:
            pruner = Future()
            pruner.set_result(load_pruner(config, warm=True))
        else:
            pruner = load_pruner_async(config)
        _WORKER["pruner"] = pruner
    except Exception as exc:  # noqa: BLE001 - handed to the main process by the tasks
        _WORKER["error"] = exc


def _lazy_pruner(config: MatchConfig, single_thread: bool) -> Callable[[], object]:
    """A loader of the pruner that loads it once, on its first call (one torch thread in a pool worker)."""

    @functools.cache
    def load():
        if single_thread:
            import torch

            torch.set_num_threads(1)
        return load_pruner(config, warm=True)

    return load


def _worker_state() -> dict:
    """This process's state; raises a failure of its set-up, or of the pruner's loading once it is known."""
    if "error" in _WORKER:
        raise _WORKER["error"]
    pruner = _WORKER["pruner"]
    if pruner.done() and pruner.exception() is not None:
        raise pruner.exception()
    return _WORKER


def _extract_task(path: str) -> tuple[str, str | None]:
    """Extract (or find cached) features of `path`; (path, None) on success, (path, error message) else."""
    cache = _worker_state()["cache"]
    try:
        cache.get(path)
        return path, None
    except InputError as exc:
        return path, str(exc)


def _match_task(task: tuple[str, str, str, str, np.ndarray, np.ndarray, str | None]) -> PairResult:
    """Match one pair: (name0, name1, path0, path1, K0, K1, geometry or None for the config's) -> PairResult."""
    from sfmcli.pipeline import match_features

    name0, name1, path0, path1, K0, K1, geometry = task
    state = _worker_state()
    cache, config = state["cache"], state["config"]
    if geometry is not None and geometry != config.geometry:
        config = replace(config, geometry=geometry)
    res = match_features(cache.get(path0), cache.get(path1), K0, K1, config, state["pruner"].result())
    return PairResult.from_match(name0, name1, res)


def auto_workers(num_pairs: int) -> int:
    """The default number of worker processes for `num_pairs` pairs: the CPU count, at most 4, and no more
    than one per PAIRS_PER_WORKER pairs (at least 1)."""
    return max(1, min(os.cpu_count() or 1, 4, num_pairs // PAIRS_PER_WORKER))


class WorkerPool:
    """Runs extraction and matching tasks with `workers` processes (spawn start, one thread each), or in
    this process when `workers` <= 1; `workers=None` picks `auto_workers(num_pairs)`. Use as a context
    manager (scripts using workers > 1 need the `if __name__ == "__main__":` guard, as for any spawn-started
    multiprocessing)."""

    def __init__(self, config: MatchConfig, cache_dir: str | os.PathLike | None, workers: int | None = 1,
                 num_pairs: int = 0):
        config.validate()
        if workers is None:
            workers = auto_workers(num_pairs)
        if workers < 1:
            raise InputError(f"--workers must be at least 1, got {workers}")
        self.config = config
        self.cache_dir = None if cache_dir is None else str(Path(cache_dir).expanduser())
        self.workers = workers
        self._pool = None

    def __enter__(self) -> WorkerPool:
        if self.workers > 1:
            import multiprocessing

            from sfmcli.evaluation.parallel import one_blas_thread

            ctx = multiprocessing.get_context("spawn")
            with one_blas_thread():
                self._pool = ctx.Pool(self.workers, initializer=_init_worker,
                                      initargs=(self.config, self.cache_dir, True))
        else:
            _init_worker(self.config, self.cache_dir, False)
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(terminate=exc_type is not None)

    def close(self, terminate: bool = False) -> None:
        """Wait for the worker processes to finish (or stop them at once with `terminate`)."""
        if self._pool is not None:
            if terminate:
                self._pool.terminate()
            else:
                self._pool.close()
            self._pool.join()
            self._pool = None

    def _map(self, fn, tasks: list) -> Iterator:
        if self._pool is None:
            return map(fn, tasks)
        chunksize = max(1, min(8, len(tasks) // (4 * self.workers)))
        return self._pool.imap_unordered(fn, tasks, chunksize=chunksize)

    def extract(self, images: Sequence[ImageEntry], progress: Progress | None = None) -> dict[str, str]:
        """Extract (or load from the cache) every image's features; returns {name: error} for the images that
        could not be read (they are left out downstream)."""
        by_path = {str(e.path): e.name for e in images}
        failed = {}
        for done, (path, error) in enumerate(self._map(_extract_task, list(by_path)), start=1):
            if error is not None:
                failed[by_path[path]] = error
            if progress:
                progress("extract", done, len(by_path))
        return failed

    def features(self, entry: ImageEntry) -> Features:
        """Features of one image from the disk cache (extracting them if needed)."""
        return FeatureCache.for_config(self.cache_dir, self.config, memory=0).get(entry.path)

    def match(self, pairs: Sequence[Pair], images: dict[str, ImageEntry], intrinsics: dict[str, np.ndarray],
              journal: PairJournal | None = None, progress: Progress | None = None, max_pairs: int | None = None,
              geometry: Callable[[str, str], str] | None = None, flush_every: int = 32,
              flush_seconds: float = 20.0) -> dict[Pair, PairResult]:
        """Match `pairs` (names into `images`, intrinsics (3,3) per name; `geometry(name0, name1)` picks a
        pair's model when given, else the config's); results are flushed to `journal` every `flush_every`
        pairs or `flush_seconds`. After `max_pairs` new pairs, flush and raise StopRequested. On any exception
        the finished pairs are flushed first; on a KeyboardInterrupt (Ctrl-C) with SIGINT and SIGTERM ignored
        while they are written, then Interrupted is raised."""
        tasks = [(a, b, str(images[a].path), str(images[b].path), intrinsics[a], intrinsics[b],
                  geometry(a, b) if geometry else None) for a, b in pairs]
        out: dict[Pair, PairResult] = {}
        pending: list[PairResult] = []
        last_flush = time.monotonic()

        def flush() -> None:
            nonlocal pending, last_flush
            if journal is not None:
                journal.write(pending)
            pending, last_flush = [], time.monotonic()

        try:
            for done, res in enumerate(self._map(_match_task, tasks), start=1):
                out[(res.name0, res.name1)] = res
                pending.append(res)
                if len(pending) >= flush_every or time.monotonic() - last_flush > flush_seconds:
                    flush()
                if progress:
                    progress("match", done, len(tasks))
                if max_pairs is not None and done >= max_pairs and done < len(tasks):
                    raise StopRequested(f"stopped after {done} of {len(tasks)} pairs (--max-pairs)")
        except KeyboardInterrupt:
            with signals_ignored():
                flush()
                self.close(terminate=True)
            raise Interrupted(0 if journal is None else len(journal.pairs),
                              None if journal is None else journal.folder) from None
        finally:
            flush()
        return out


# --- hloc-style HDF5 files -----------------------------------------------------------------------------

def pair_key(name0: str, name1: str) -> str:
    """HDF5 group of a pair in an hloc matches file: "<name0>/<name1>" with "/" in names replaced by "-"."""
    return "/".join(n.replace("/", "-") for n in (name0, name1))


def features_path_for(matches_path: str | os.PathLike) -> Path:
    """Default features file beside a matches file: matches.h5 -> matches-features.h5."""
    p = Path(matches_path)
    return p.with_name(f"{p.stem}-features{p.suffix or '.h5'}")


def read_h5_pairs(path: str | os.PathLike) -> tuple[set[str], dict]:
    """(pair keys "<group0>/<group1>", root attributes) of an existing matches file; (set(), {}) if absent."""
    import h5py

    path = Path(path)
    if not path.exists():
        return set(), {}
    try:
        with h5py.File(path, "r") as f:
            keys = {f"{a}/{b}" for a in f if isinstance(f[a], h5py.Group) for b in f[a]}
            return keys, dict(f.attrs)
    except OSError as exc:
        raise InputError(f"not a readable HDF5 matches file: {path} ({exc})") from exc


@contextlib.contextmanager
def _updated_h5(path: Path) -> Iterator:
    """Open a copy of `path` (or a new file) for appending; it replaces `path` when the block succeeds."""
    import h5py

    with atomic_write(path) as tmp:
        if path.exists():
            shutil.copyfile(path, tmp)
        else:
            tmp.unlink()
        with h5py.File(tmp, "a") as f:
            yield f


def write_matches_h5(path: str | os.PathLike, results: Iterable[PairResult], num_keypoints: dict[str, int],
                     attrs: dict | None = None) -> int:
    """Add pairs to an hloc matches file (atomically; existing pairs are kept, repeated ones replaced).

    Per pair: `matches0` (N0,) int32 with the index in image 1 of each final inlier of keypoint i of image 0,
    -1 elsewhere; `matching_scores0` (N0,) float32; attributes `status`, `num_matches` (putative) and the
    model matrices E / F / H / R / t when estimated. Returns the number of pairs written.
    """
    count = 0
    with _updated_h5(Path(path)) as f:
        for key, value in (attrs or {}).items():
            f.attrs[key] = value
        for res in results:
            key = pair_key(res.name0, res.name1)
            if key in f:
                del f[key]
            grp = f.create_group(key)
            m0 = np.full(num_keypoints[res.name0], -1, np.int32)
            s0 = np.zeros(num_keypoints[res.name0], np.float32)
            sel = res.matches[res.inliers]
            m0[sel[:, 0]] = sel[:, 1]
            s0[sel[:, 0]] = res.scores[res.inliers]
            grp.create_dataset("matches0", data=m0)
            grp.create_dataset("matching_scores0", data=s0)
            grp.attrs["status"] = res.status
            grp.attrs["geometry"] = res.geometry
            grp.attrs["num_matches"] = len(res.matches)
            for name in ("E", "F", "H", "R", "t"):
                value = getattr(res, name)
                if value is not None:
                    grp.attrs[name] = np.asarray(value, np.float64)
            count += 1
    return count


def write_features_h5(path: str | os.PathLike, features: Iterable[tuple[str, Features]]) -> None:
    """Add images to an hloc features file (atomically): `/<name>/keypoints` (N,2) float32 pixels (pixel
    centres at integers, as hloc), `descriptors` (128,N) float32 (hloc's layout), `scores` (N,),
    `image_size` (2,) (w, h), and `sizes` (N,) and `angles` (N,) degrees (SIFT's, which COLMAP's database keeps).
    Images already in the file are kept as they are."""
    with _updated_h5(Path(path)) as f:
        for name, feat in features:
            if name in f:
                continue
            grp = f.create_group(name)
            grp.create_dataset("keypoints", data=np.asarray(feat.keypoints, np.float32))
            grp.create_dataset("descriptors", data=np.ascontiguousarray(np.asarray(feat.descriptors, np.float32).T))
            grp.create_dataset("scores", data=np.asarray(feat.scores, np.float32))
            grp.create_dataset("image_size", data=np.asarray(feat.image_size, np.int64))
            grp.create_dataset("sizes", data=np.asarray(feat.sizes, np.float32))
            grp.create_dataset("angles", data=np.asarray(feat.angles, np.float32))


def read_features_h5(path: str | os.PathLike) -> dict[str, Features]:
    """The images of an hloc features file written by `write_features_h5` (image name, "/" for sub-folders as
    hloc nests them -> Features; sizes and angles zero where the file has none). InputError for a file that is not
    one."""
    import h5py

    out = {}
    try:
        with h5py.File(path, "r") as f:
            groups: list[tuple[str, h5py.Group]] = []
            f.visititems(lambda name, obj: groups.append((name, obj))
                         if isinstance(obj, h5py.Group) and "keypoints" in obj else None)
            for name, grp in groups:
                kp = np.asarray(grp["keypoints"], np.float32)
                n = len(kp)
                extra = {k: np.asarray(grp[k], np.float32) if k in grp else np.zeros(n, np.float32)
                         for k in ("sizes", "angles")}
                out[name] = Features(kp, np.ascontiguousarray(np.asarray(grp["descriptors"], np.float32).T),
                                     np.asarray(grp["scores"], np.float32), extra["sizes"], extra["angles"],
                                     tuple(int(v) for v in np.asarray(grp["image_size"])))
    except (OSError, KeyError) as exc:
        raise InputError(f"not a features file of match-pairs: {path} ({exc})") from None
    return out


def read_matches_h5(path: str | os.PathLike) -> tuple[dict[tuple[str, str], PairResult], dict]:
    """The pairs of a matches file written by `write_matches_h5` ((group0, group1) -> PairResult whose matches are
    the pair's final inliers, all kept and inliers, with its status, geometry and model matrices) and the file's
    root attributes. InputError for a file that is not one."""
    import h5py

    out = {}
    try:
        with h5py.File(path, "r") as f:
            attrs = dict(f.attrs)
            for a in f:
                for b, grp in f[a].items():
                    m0 = np.asarray(grp["matches0"])
                    i0 = np.flatnonzero(m0 >= 0)
                    m = len(i0)
                    mats = {k: np.asarray(grp.attrs[k], np.float64) if k in grp.attrs else None
                            for k in ("E", "F", "H", "R", "t")}
                    out[(a, b)] = PairResult(a, b, str(grp.attrs["status"]), str(grp.attrs["geometry"]),
                                             np.stack([i0, m0[i0]], axis=1).astype(np.int32),
                                             np.asarray(grp["matching_scores0"], np.float32)[i0], np.ones(m, bool),
                                             np.ones(m, bool), **mats)
    except (OSError, KeyError) as exc:
        raise InputError(f"not a matches file of match-pairs: {path} ({exc})") from None
    return out, attrs


def merge_h5(inputs: Sequence[str | os.PathLike], output: str | os.PathLike) -> int:
    """Merge hloc HDF5 files (shard outputs: matches or features) into `output` (atomically); a group in
    several inputs is taken from the first. Root attributes must agree (same settings). Returns the number
    of top-level-and-second-level groups copied (pairs for matches files, images for features files)."""
    import h5py

    if not inputs:
        raise InputError("nothing to merge: give the shard files to merge")
    count = 0
    attrs: dict | None = None
    with _updated_h5(Path(output)) as out:
        for src in inputs:
            src = Path(src)
            if not src.is_file():
                raise InputError(f"shard file not found: {src}")
            try:
                fin = h5py.File(src, "r")
            except OSError as exc:
                raise InputError(f"not a readable HDF5 file: {src} ({exc})") from exc
            with fin:
                src_attrs = {k: fin.attrs[k] for k in fin.attrs}
                if attrs is None:
                    attrs = src_attrs
                    for k, v in attrs.items():
                        out.attrs[k] = v
                elif str(src_attrs) != str(attrs):
                    raise InputError(f"cannot merge {src}: it was made with other settings than {inputs[0]}")
                count += _copy_missing(fin, out)
    return count


def merge_shards(shards: Sequence[str | os.PathLike], output: str | os.PathLike,
                 features: str | os.PathLike | None = None) -> tuple[int, int]:
    """Merge `match-pairs` shard outputs (matches files; their features files are found by
    `features_path_for`) into `output` and `features` (default `features_path_for(output)`). Features files
    given among `shards` (as a glob like matches-*.h5 would) are recognised and not merged as matches.
    Returns (pairs, images) copied."""
    paths = [Path(s) for s in shards]
    feature_files = {features_path_for(p) for p in paths}
    paths = [p for p in paths if p not in feature_files]
    pairs = merge_h5(paths, output)
    images = merge_h5([features_path_for(p) for p in paths], features or features_path_for(output))
    return pairs, images


def _copy_missing(src, dst, prefix: str = "") -> int:
    """Copy the groups holding datasets (images or pairs) of `src` that `dst` lacks; returns how many."""
    import h5py

    count = 0
    for name, obj in src.items():
        path = f"{prefix}/{name}" if prefix else name
        if not isinstance(obj, h5py.Group):
            continue
        if any(isinstance(v, h5py.Dataset) for v in obj.values()):
            if path not in dst:
                src.file.copy(obj, dst, name=path)
                count += 1
        else:
            count += _copy_missing(obj, dst, path)
    return count


def config_settings(config: MatchConfig) -> dict:
    """The settings that determine a pair's result (the journal / output files must agree on them)."""
    keys = ("max_keypoints", "rootsift", "sift_max_size", "sift_contrast", "sift_keep", "ratio", "mutual",
            "geometry", "estimator", "prune", "threshold_px", "confidence", "max_iters", "seed", "weights",
            "reverify", "pruned_only")
    settings = {k: v for k, v in asdict(config).items() if k in keys}
    settings["journal_version"] = JOURNAL_VERSION
    return settings


# (images, their sizes) -> (intrinsics (3,3) per name, geometry(name0, name1)); see run_match_pairs
CameraRule = tuple[str, Callable[[list[ImageEntry], dict[str, tuple[int, int]]],
                                 tuple[dict[str, np.ndarray], Callable[[str, str], str]]]]


def run_match_pairs(pairs_file: str | os.PathLike, images_dir: str | os.PathLike, output: str | os.PathLike,
                    config: MatchConfig, workers: int | None = 1, shard: str | None = None,
                    features: str | os.PathLike | None = None, cache_dir: str | os.PathLike | None = None,
                    overwrite: bool = False, progress: Progress | None = None,
                    max_pairs: int | None = None, cameras: CameraRule | None = None) -> dict:
    """The `sfmcli match-pairs` command: match the pairs of an hloc pairs file (names relative to
    `images_dir`), optionally one shard "i/n" of them, into hloc HDF5 files `output` (matches) and
    `features` (default `features_path_for(output)`).

    Resumable: pairs already in `output` (either order) are skipped and finished pairs are journaled in
    `<output>.partial/` until the files are rewritten (atomically) at the end. Images that cannot be read
    are skipped with their pairs. Intrinsics come from EXIF or the prior and every pair gets config.geometry, unless
    `cameras` = (name, rule) gives them: rule(images, sizes) -> (intrinsics per name, geometry(name0, name1)), e.g.
    `sfmcli colmap`'s (its name is recorded in the file's settings). Returns a summary dict (counts, skipped
    images, timings)."""
    t_start = time.perf_counter()
    output = Path(output)
    features = Path(features) if features else features_path_for(output)
    images_dir = Path(images_dir)
    if not images_dir.is_dir():
        raise InputError(f"--images must be a folder: {images_dir}")
    from sfmcli.datasets.pairs import read_pairs
    from sfmcli.intrinsics import resolve_intrinsics

    pairs = shard_pairs(unique_pairs((p.name0, p.name1) for p in read_pairs(pairs_file, require_gt=False)),
                        shard)
    settings = {**config_settings(config), **({"cameras": cameras[0]} if cameras else {})}
    settings_json = json.dumps(settings, sort_keys=True, default=str)
    journal = PairJournal(output.with_name(output.name + ".partial"), settings)
    if overwrite:
        for path in (output, features):
            path.unlink(missing_ok=True)
        journal.clear()
    existing, attrs = read_h5_pairs(output)
    if existing and attrs.get("sfmcli_settings") != settings_json:
        raise InputError(f"{output} was written with other settings; use --overwrite to replace it")
    journaled = journal.start(resume=True)
    names = sorted({n for p in pairs for n in p})
    images = {n: ImageEntry(n, images_dir / n) for n in names}
    timings: dict[str, float] = {}
    with WorkerPool(config, cache_dir, workers, num_pairs=len(pairs)) as pool:
        t = time.perf_counter()
        failed = pool.extract(list(images.values()), progress)
        timings["extract"] = time.perf_counter() - t
        feats = {n: pool.features(e) for n, e in images.items() if n not in failed}
        if cameras is None:
            intrinsics = {n: resolve_intrinsics(images[n].path, f.image_size)[0] for n, f in feats.items()}
            geometry = None
        else:
            intrinsics, geometry = cameras[1]([images[n] for n in feats], {n: f.image_size for n, f in feats.items()})
        readable = [p for p in pairs if p[0] in feats and p[1] in feats]
        if pairs and not readable:
            if not journaled:
                journal.clear()
            first = sorted(failed.items())[0]
            raise InputError(f"none of the {len(pairs)} pairs of {pairs_file} can be matched: {len(failed)} of "
                             f"their images cannot be read (first: {first[1]})")
        done_before = {p for p in readable if pair_key(*p) in existing or pair_key(p[1], p[0]) in existing}
        todo = [p for p in readable if p not in journaled and p not in done_before]
        t = time.perf_counter()
        results = {p: journaled[p] for p in readable if p in journaled}
        results.update(pool.match(todo, images, intrinsics, journal, progress, max_pairs, geometry=geometry))
        timings["match"] = time.perf_counter() - t
    t = time.perf_counter()
    write_features_h5(features, feats.items())
    new = [results[p] for p in readable if p in results]
    write_matches_h5(output, new, {n: len(f) for n, f in feats.items()}, {"sfmcli_settings": settings_json})
    timings["write"] = time.perf_counter() - t
    journal.clear()
    timings["total"] = time.perf_counter() - t_start
    return {"num_pairs": len(pairs), "already_done": len(done_before), "resumed": len(results) - len(todo),
            "matched": len(todo), "written": len(new), "ok": sum(1 for r in new if r.status == "ok"),
            "failed": sum(1 for r in new if r.status != "ok"), "pairs_skipped": len(pairs) - len(readable),
            "skipped": [{"name": n, "reason": msg} for n, msg in sorted(failed.items())],
            "matches": str(output), "features": str(features),
            "timings_s": {k: round(v, 3) for k, v in timings.items()}}
