"""Retrieval pairs: each image with its K most similar images by COLMAP's vocabulary-tree retrieval
(pycolmap's `VisualIndex`, queried through its `VocabTreePairGenerator`), the vocabulary built from the
collection's own SIFT descriptors; and the `--pairs` specs that combine it with the other pairings
("retrieval:10+sequential:5").

Work folder (cache, resumable): `vocab-<key>.bin` (the vocabulary), `features-<key>.db` (keypoints and
uint8 descriptors for the pair generator, removed once every image is queried) and `neighbours-<key>.jsonl`
(one line per queried image, appended as they come, so an interrupted run queries only the rest). The key
hashes the image names, K and the caller's feature settings (with the files' contents).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from sfmcli import batch
from sfmcli.batch import Pair, Skipped
from sfmcli.errors import InputError
from sfmcli.features import Features, colmap_descriptors, colmap_keypoints, file_digest
from sfmcli.io import atomic_write, native_stderr_silenced

VOCAB_WORDS = 8192  # visual words at most (fewer for small collections, see vocabulary_size)
POINTS_PER_WORD = 32  # descriptors sampled per visual word (k-means training set)
BUILD_ITERATIONS = 10  # k-means iterations (one round)
QUERY_FEATURES = 2000  # each image is indexed and queried by its largest-scale features, at most this many
RETRIEVAL_VERSION = 2  # bump when the cached files' meaning changes

FeatureSource = Callable[[str], Features]  # an image's SIFT, by name


def parse_k(part: str) -> int:
    """K of a "retrieval:K" spec part (K >= 1); InputError otherwise."""
    _, _, k = part.partition(":")
    if part.split(":")[0] != "retrieval" or not k.isdigit() or int(k) < 1:
        raise InputError(f"--pairs retrieval needs a number of neighbours K >= 1, e.g. retrieval:10, got {part!r}")
    return int(k)


def split_spec(spec: str) -> list[str]:
    """The parts of a `--pairs` spec joined by '+' (a file that exists is one part); InputError for an
    empty part."""
    if Path(spec).exists():
        return [spec]
    parts = spec.split("+")
    if any(not p.strip() for p in parts):
        raise InputError(f"--pairs: empty part in {spec!r} (join pairings with '+', e.g. retrieval:10+sequential:5)")
    return [p.strip() for p in parts]


def check_spec(spec: str) -> None:
    """InputError for a `--pairs` spec with a part that is no pairing and no file."""
    for part in split_spec(spec):
        if part.startswith("retrieval"):
            parse_k(part)
        else:
            batch.make_pairs(part, [])


def estimate_num_pairs(spec: str, num_images: int) -> int:
    """An upper bound on the pairs of `spec` for `num_images` images, before any feature is extracted."""
    total = 0
    exhaustive = num_images * (num_images - 1) // 2
    for part in split_spec(spec):
        if part.startswith("retrieval"):
            total += num_images * parse_k(part)
        elif part == "exhaustive" or part.startswith("sequential"):
            total += len(batch.make_pairs(part, [str(i) for i in range(num_images)])[0])
        else:
            total += sum(1 for line in Path(part).read_text().splitlines() if line.strip() and line[0] != "#")
    return min(total, exhaustive)


def make_pairs(spec: str, names: Sequence[str], features: FeatureSource | None = None,
               work_dir: str | os.PathLike | None = None, key: dict | None = None,
               progress: batch.Progress | None = None) -> tuple[list[Pair], list[Skipped]]:
    """The pairs of a `--pairs` spec: parts "exhaustive", "sequential:K", "retrieval:K" or a pairs file,
    joined by '+' (their union, first occurrence kept). Retrieval parts need `features` and `work_dir`
    (see `retrieval_pairs`). Returns (pairs, images of a pairs file that are not among `names`)."""
    pairs: list[Pair] = []
    skipped: list[Skipped] = []
    for part in split_spec(spec):
        if part.startswith("retrieval"):
            k = parse_k(part)
            if features is None or work_dir is None:
                raise InputError("--pairs retrieval needs the images' features")
            pairs += retrieval_pairs(names, features, k, work_dir, key, progress)
        else:
            p, s = batch.make_pairs(part, names)
            pairs += p
            skipped += s
    return batch.unique_pairs(pairs), skipped


def feature_key(config, images: Sequence[batch.ImageEntry]) -> dict:
    """What an image's SIFT depends on, for `retrieval_pairs`' cache key: the MatchConfig's SIFT settings
    and each file's content."""
    stats = {e.name: file_digest(e.path.resolve()) for e in images}
    return {"sift": [config.max_keypoints, config.rootsift, config.sift_max_size, config.sift_contrast,
                     config.sift_keep], "files": batch.settings_digest(stats)}


def vocabulary_size(num_descriptors: int) -> int:
    """Visual words for a collection of `num_descriptors`: the largest power of two with POINTS_PER_WORD
    descriptors each, between 16 and VOCAB_WORDS."""
    words = 16
    while words * 2 <= VOCAB_WORDS and words * 2 * POINTS_PER_WORD <= num_descriptors:
        words *= 2
    return words


def build_vocabulary(names: Sequence[str], features: FeatureSource, path: Path,
                     progress: batch.Progress | None = None) -> int:
    """Train a vocabulary (k-means, `vocabulary_size` words) on an even sample of every image's descriptors,
    at most VOCAB_WORDS x POINTS_PER_WORD in all (so its cost does not grow with the collection), and write
    it to `path` (atomically). Returns the number of words."""
    import pycolmap

    budget = VOCAB_WORDS * POINTS_PER_WORD
    per_image = max(1, -(-budget // max(1, len(names))))  # rounded up: the budget is reached
    sample = []
    for done, name in enumerate(names, start=1):
        desc = colmap_descriptors(features(name).descriptors)
        if len(desc) > per_image:
            desc = desc[np.linspace(0, len(desc) - 1, per_image).round().astype(int)]
        sample.append(desc)
        if progress:
            progress("vocabulary", done, len(names))
    data = np.concatenate(sample).astype(np.float32) if sample else np.zeros((0, 128), np.float32)
    if len(data) < 16:
        raise InputError(f"too few SIFT features for retrieval ({len(data)} in {len(names)} images)")
    words = vocabulary_size(len(data))
    options = pycolmap.VisualIndex.BuildOptions()
    options.num_visual_words, options.num_iterations, options.num_rounds = words, BUILD_ITERATIONS, 1
    # one thread: k-means on several summed in thread order, and a loaded machine then gave another vocabulary (and
    # other neighbours) for the same descriptors (CI, 2026-12-21)
    options.num_threads = 1
    pycolmap.set_random_seed(0)  # k-means initialisation: the same vocabulary for the same descriptors
    index = pycolmap.VisualIndex.create(128, 64)
    # faiss's k-means writes its warnings to stderr itself: shown only with COLMAP's log (colmap --verbose)
    with native_stderr_silenced(os.environ.get("GLOG_minloglevel") != "0"):
        index.build(options, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT, data))
    with atomic_write(path, suffix=".bin") as tmp:
        index.write(tmp)
    return words


def _write_features_db(path: Path, names: Sequence[str], features: FeatureSource,
                       progress: batch.Progress | None) -> None:
    """A COLMAP database at `path` (atomically) holding only images, keypoints and uint8 descriptors."""
    import pycolmap

    with atomic_write(path, suffix=".db") as tmp:
        tmp.unlink()
        with pycolmap.Database.open(tmp) as db, pycolmap.DatabaseTransaction(db):
            camera_id = db.write_camera(pycolmap.Camera.create_from_model_name(
                pycolmap.INVALID_CAMERA_ID, "SIMPLE_PINHOLE", 1.0, 1, 1))
            for done, name in enumerate(names, start=1):
                feat = features(name)
                image_id = db.write_image(pycolmap.Image(name=name, camera_id=camera_id))
                db.write_keypoints(image_id, colmap_keypoints(feat))
                db.write_descriptors(image_id, pycolmap.FeatureDescriptors(
                    pycolmap.FeatureExtractorType.SIFT, colmap_descriptors(feat.descriptors).reshape(-1, 128)))
                if progress:
                    progress("index", done, len(names))


def _read_neighbours(path: Path) -> dict[str, list[str]]:
    """Queries finished so far ({name: neighbours}); a torn last line (killed mid-write) is ignored."""
    done: dict[str, list[str]] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue
            done[record["query"]] = record["neighbours"]
    return done


def cache_paths(work_dir: str | os.PathLike, names: Sequence[str], k: int,
                key: dict | None = None) -> tuple[Path, Path, Path]:
    """(vocabulary, features database, neighbours journal) of `retrieval_pairs` in `work_dir`."""
    digest = batch.settings_digest({"names": list(names), "k": k, "features": key or {},
                                    "version": RETRIEVAL_VERSION, "words": VOCAB_WORDS,
                                    "points_per_word": POINTS_PER_WORD, "iterations": BUILD_ITERATIONS,
                                    "query_features": QUERY_FEATURES})
    return tuple(Path(work_dir) / f"{stem}-{digest}{ext}" for stem, ext in
                 (("vocab", ".bin"), ("features", ".db"), ("neighbours", ".jsonl")))


def retrieval_pairs(names: Sequence[str], features: FeatureSource, k: int, work_dir: str | os.PathLike,
                    key: dict | None = None, progress: batch.Progress | None = None) -> list[Pair]:
    """Each image of `names` with its `k` most similar other images (COLMAP's vocabulary-tree retrieval on
    a vocabulary built from these images' descriptors, each image indexed and queried by its QUERY_FEATURES
    largest-scale features), as pairs (query, neighbour) in `names` order without
    repeats. With k >= len(names) - 1 every pair (exhaustive). Cached and resumable in `work_dir` (see the
    module docstring); `key` holds what the features depend on (`feature_key`)."""
    import pycolmap

    if k < 1:
        raise InputError(f"--pairs retrieval needs K >= 1, got {k}")
    names = list(names)
    if k >= len(names) - 1:
        return batch.exhaustive_pairs(names)
    pycolmap.logging.minloglevel = max(pycolmap.logging.minloglevel, 2)  # no per-image INFO lines
    vocab, db_path, journal = cache_paths(work_dir, names, k, key)
    vocab.parent.mkdir(parents=True, exist_ok=True)
    done = _read_neighbours(journal)
    todo = [n for n in names if n not in done]
    if todo:
        if not vocab.exists():
            build_vocabulary(names, features, vocab, progress)
        if not db_path.exists():
            _write_features_db(db_path, names, features, progress)
        options = pycolmap.VocabTreePairingOptions()
        options.vocab_tree_path = str(vocab)
        options.num_images = k + 1  # the query itself may come back among its own results
        options.max_num_features = QUERY_FEATURES  # COLMAP keeps the largest scales
        # one thread: with all cores, a loaded machine gave other neighbours for the same queries (CI, 2026-12-21)
        options.num_threads = 1
        with pycolmap.Database.open(db_path) as db:
            ids = {im.name: im.image_id for im in db.read_all_images()}
            name_of = {i: n for n, i in ids.items()}
            generator = pycolmap.VocabTreePairGenerator(options, db, [ids[n] for n in todo])
            with open(journal, "a") as out:
                count = 0
                while not generator.has_finished():
                    found = generator.next()
                    count += 1
                    if progress:
                        progress("retrieval", len(names) - len(todo) + count, len(names))
                    if not found:  # a query without results (recorded below with no neighbours)
                        continue
                    query = name_of[found[0][0]]
                    neighbours = [name_of[b] for a, b in found if b != found[0][0]][:k]
                    out.write(json.dumps({"query": query, "neighbours": neighbours}) + "\n")
                    out.flush()
                    done[query] = neighbours
        missing = [n for n in names if n not in done]
        if missing:  # an image without features returns no pairs: it is recorded with no neighbours
            with open(journal, "a") as out:
                for n in missing:
                    out.write(json.dumps({"query": n, "neighbours": []}) + "\n")
                    done[n] = []
        db_path.unlink(missing_ok=True)
    return batch.unique_pairs((q, n) for q in names for n in done.get(q, []))


def write_pairs_file(path: str | os.PathLike, pairs: Sequence[Pair]) -> None:
    """An hloc pairs file: two image names a line (atomically)."""
    with atomic_write(path, suffix=".txt") as tmp:
        tmp.write_text("".join(f"{a} {b}\n" for a, b in pairs))


def check_k(k: int) -> None:
    """InputError unless `sfmcli pairs retrieval --k` is at least 1."""
    if k < 1:
        raise InputError(f"--k must be at least 1, got {k}")


def run_pairs(inputs: Sequence[str | os.PathLike], output: str | os.PathLike, config, k: int,
              recursive: bool = False, cache_dir: str | os.PathLike | None = None,
              work_dir: str | os.PathLike = "~/.cache/sfmcli/retrieval", workers: int | None = None,
              progress: batch.Progress | None = None) -> dict:
    """The `sfmcli pairs retrieval` command: the images of `inputs` (names as `sfmcli colmap` gives them),
    SIFT by `config` (a MatchConfig; cached in `cache_dir`), each image's `k` most similar images
    (`retrieval_pairs`, work files in `work_dir`) -> the hloc pairs file `output`. Returns a summary
    {"num_images", "num_pairs", "k", "output", "skipped"}."""
    check_k(k)
    images, skipped = batch.collect_images(inputs, recursive)
    with batch.WorkerPool(config, cache_dir, workers, num_pairs=len(images) * k) as pool:
        failed = pool.extract(images, progress)
        skipped += [Skipped(name, f"cannot be read: {msg}") for name, msg in failed.items()]
        images = [e for e in images if e.name not in failed]
        if len(images) < 2:
            raise InputError(f"fewer than 2 readable images among the {len(images) + len(failed)} given")
        by_name = {e.name: e for e in images}
        pairs = retrieval_pairs([e.name for e in images], lambda n: pool.features(by_name[n]), k,
                                Path(work_dir).expanduser(), feature_key(config, images), progress)
    write_pairs_file(output, pairs)
    return {"num_images": len(images), "num_pairs": len(pairs), "k": k, "output": str(output),
            "skipped": [{"name": s.name, "reason": s.reason} for s in skipped]}
