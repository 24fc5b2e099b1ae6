"""On-disk feature cache for the benchmarks: one npz per image and extraction settings.

Keys come from `sfmcli.features.feature_cache_key` (the file's content and the settings), the files are
written with `Features.save` (atomic), so an interrupted run never leaves a half-written entry and reruns
skip extraction.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

from sfmcli.errors import InputError
from sfmcli.features import (
    SIFT_CONTRAST,
    SIFT_KEEP_DEFAULT,
    SIFT_MAX_SIZE,
    Features,
    extract_sift,
    feature_cache_key,
    load_image,
)

DEFAULT_CACHE_DIR = Path("~/.cache/sfmcli/features")


class FeatureCache:
    """SIFT features of image files, extracted once per (image, settings) and kept in `cache_dir`.

    `cache_dir=None` disables the disk cache; the last `memory` images are also kept in memory (an image
    is used by several consecutive pairs). An unreadable cache entry is re-extracted. Counters `hits` and
    `misses` tell how many images came from disk and how many were extracted; `sources` says which.
    """

    def __init__(self, cache_dir: str | os.PathLike | None, max_keypoints: int, rootsift: bool = False,
                 memory: int = 8, max_size: int | None = SIFT_MAX_SIZE, contrast: float = SIFT_CONTRAST,
                 keep: str = SIFT_KEEP_DEFAULT):
        self.cache_dir = None if cache_dir is None else Path(cache_dir).expanduser()
        self.settings = {"extractor": "sift", "max_keypoints": int(max_keypoints), "rootsift": bool(rootsift),
                         "max_size": max_size, "contrast": float(contrast), "keep": keep}
        self.hits = 0
        self.misses = 0
        self.sources: dict[Path, str] = {}  # image -> "extracted" or "cached" (read from the disk cache)
        self.memory = memory
        self._memory: OrderedDict[Path, Features] = OrderedDict()

    @classmethod
    def for_config(cls, cache_dir: str | os.PathLike | None, config, memory: int = 8) -> FeatureCache:
        """The cache extracting as the MatchConfig `config` says (keypoints, RootSIFT, size, contrast, keep)."""
        return cls(cache_dir, config.max_keypoints, config.rootsift, memory=memory, max_size=config.sift_max_size,
                   contrast=config.sift_contrast, keep=config.sift_keep)

    def get(self, image_path: str | os.PathLike) -> Features:
        """Features (strongest or largest first, pixel coordinates of the full-size image) of `image_path`.

        Raises InputError (from `load_image`) when the image is missing or unreadable.
        """
        path = Path(image_path)
        if path in self._memory:
            self._memory.move_to_end(path)
            return self._memory[path]
        entry = None
        if self.cache_dir is not None and path.is_file():
            entry = self.cache_dir / f"{feature_cache_key(path, self.settings)}.npz"
        feats = self._load(entry)
        if feats is None:
            loaded = load_image(path)
            feats = extract_sift(loaded.image, self.settings["max_keypoints"], self.settings["rootsift"],
                                 self.settings["max_size"], self.settings["contrast"], self.settings["keep"])
            self.misses += 1
            self.sources[path] = "extracted"
            if entry is not None:
                feats.save(entry)
        else:
            self.hits += 1
            self.sources.setdefault(path, "cached")
        self._memory[path] = feats
        while len(self._memory) > self.memory:
            self._memory.popitem(last=False)
        return feats

    @staticmethod
    def _load(entry: Path | None) -> Features | None:
        if entry is None or not entry.is_file():
            return None
        try:
            return Features.load(entry)
        except InputError:
            return None
