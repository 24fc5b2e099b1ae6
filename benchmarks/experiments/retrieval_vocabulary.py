"""Retrieval: a vocabulary built from the collection's own SIFT against one built once elsewhere (as a
shipped vocabulary would be), on a mixed folder whose scenes are known.

    python -m benchmarks.experiments.retrieval_vocabulary --photos ../shared/data/train_photos \
        --cache-dir runs/retrieval/cache_union --work runs/vocab --k 10

The collections are split in two halves (alternately, by name). On each half, retrieval:K runs twice:
with the vocabulary of the half's own descriptors (what `--pairs retrieval:K` does), and with a vocabulary
built from the other half's descriptors (images never seen by the index being queried). Reported per run:
the share of retrieved pairs within one collection (precision) and the share of images with at least one
partner from their own collection. SIFT comes from the `sfmcli colmap` feature cache (its settings).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

from sfmcli import batch, retrieval
from sfmcli.features import COLMAP_CONTRAST
from sfmcli.pipeline import MatchConfig

CONFIG = MatchConfig(max_keypoints=8192, rootsift=True, sift_contrast=COLMAP_CONTRAST, sift_keep="scale")


def scores(names: list[str], pairs: list[tuple[str, str]]) -> dict:
    same = [a.split("/")[0] == b.split("/")[0] for a, b in pairs]
    found = {n for (a, b), s in zip(pairs, same, strict=True) if s for n in (a, b)}
    return {"pairs": len(pairs), "precision": sum(same) / max(1, len(pairs)),
            "images_with_a_partner": len(found & set(names)) / len(names)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--photos", required=True)
    parser.add_argument("--cache-dir", required=True)
    parser.add_argument("--work", required=True)
    parser.add_argument("--k", type=int, default=10)
    args = parser.parse_args(argv)
    images, _ = batch.collect_images([args.photos], recursive=True)
    collections = sorted({e.name.split("/")[0] for e in images})
    halves = [[e for e in images if collections.index(e.name.split("/")[0]) % 2 == h] for h in (0, 1)]
    with batch.WorkerPool(CONFIG, args.cache_dir, 1) as pool:
        by_name = {e.name: e for e in images}

        def sift(name: str):
            return pool.features(by_name[name])

        work = Path(args.work)
        shutil.rmtree(work, ignore_errors=True)
        results = []
        for h, half in enumerate(halves):
            names = [e.name for e in half]
            other = [e.name for e in halves[1 - h]]
            for source in ("own", "other half"):
                folder = work / f"half{h}-{source.replace(' ', '_')}"
                key = retrieval.feature_key(CONFIG, half)
                t = time.perf_counter()
                if source == "other half":  # a vocabulary from the other half, where retrieval_pairs looks
                    vocab = retrieval.cache_paths(folder, names, args.k, key)[0]
                    vocab.parent.mkdir(parents=True)
                    retrieval.build_vocabulary(other, sift, vocab)
                pairs = retrieval.retrieval_pairs(names, sift, args.k, folder, key)
                row = {"half": h, "images": len(names), "collections": len({n.split("/")[0] for n in names}),
                       "vocabulary": source, "seconds": round(time.perf_counter() - t, 1), **scores(names, pairs)}
                results.append(row)
                print(json.dumps(row), flush=True)
    print("| half | images | vocabulary | pairs | within one collection | images with a partner of their own |")
    print("| --- | ---: | --- | ---: | ---: | ---: |")
    for r in results:
        print(f"| {r['half']} | {r['images']} | {r['vocabulary']} | {r['pairs']} | {100 * r['precision']:.1f} % | "
              f"{100 * r['images_with_a_partner']:.1f} % |")


if __name__ == "__main__":
    main()
