"""Retrieval: how many of each image's largest-scale SIFT features the vocabulary tree indexes and queries
(`sfmcli.retrieval.QUERY_FEATURES`), on a mixed folder whose scenes are known.

    python -m benchmarks.experiments.retrieval_features --photos runs/growth_quiet/photos-481 \
        --cache-dir ~/.cache/sfmcli/features --work runs/retrieval_features --k 10 --caps 0 4000 2000 1000

One vocabulary (the collection's own, as `--pairs retrieval:K` builds it) serves every cap; 0 means every
feature. Reported per cap: the query time, the pairs, the share of pairs within one collection (precision),
and the collections whose within-collection pairs leave their photos in more than one group (what mapping
cannot join). SIFT comes from the `sfmcli colmap` feature cache (its settings).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

from benchmarks.experiments.retrieval_vocabulary import CONFIG, scores
from sfmcli import batch, retrieval


def groups(names: list[str], pairs: list[tuple[str, str]]) -> dict[str, list[int]]:
    """Per collection, the sizes of the groups its own pairs join its photos into (only those split)."""
    found = batch.connected_groups(((a, b) for a, b in pairs if a.split("/")[0] == b.split("/")[0]), names)
    sizes: dict[str, list[int]] = {}
    for group in found:
        sizes.setdefault(next(iter(group)).split("/")[0], []).append(len(group))
    return {c: sorted(s, reverse=True) for c, s in sorted(sizes.items()) if len(s) > 1}

def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--photos", required=True)
    parser.add_argument("--cache-dir", required=True)
    parser.add_argument("--work", required=True)
    parser.add_argument("--k", type=int, default=10)
    parser.add_argument("--caps", type=int, nargs="+", default=[0, 4000, 2000, 1000])
    args = parser.parse_args(argv)
    images, _ = batch.collect_images([args.photos], recursive=True)
    names = [e.name for e in images]
    work = Path(args.work)
    shutil.rmtree(work, ignore_errors=True)
    with batch.WorkerPool(CONFIG, args.cache_dir, 2) as pool:
        pool.extract(images, None)
        by_name = {e.name: e for e in images}

        def sift(name: str):
            return pool.features(by_name[name])

        key = retrieval.feature_key(CONFIG, images)
        vocab = work / "vocab.bin"
        vocab.parent.mkdir(parents=True)
        retrieval.build_vocabulary(names, sift, vocab)
        rows = []
        for cap in args.caps:
            retrieval.QUERY_FEATURES = cap if cap > 0 else -1
            folder = work / f"cap{cap}"
            target = retrieval.cache_paths(folder, names, args.k, key)[0]
            target.parent.mkdir(parents=True)
            shutil.copy(vocab, target)
            t = time.perf_counter()
            pairs = retrieval.retrieval_pairs(names, sift, args.k, folder, key)
            row = {"cap": cap, "seconds": round(time.perf_counter() - t, 1), **scores(names, pairs),
                   "split": groups(names, pairs)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    print("| features per image | query time (s) | pairs | within one collection | collections left split |")
    print("| ---: | ---: | ---: | ---: | --- |")
    for r in rows:
        split = ", ".join(f"{c} {' + '.join(map(str, s))}" for c, s in r["split"].items()) or "none"
        print(f"| {r['cap'] or 'all'} | {r['seconds']} | {r['pairs']} | {100 * r['precision']:.1f} % | {split} |")


if __name__ == "__main__":
    main()
