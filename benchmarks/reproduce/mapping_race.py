"""Soak of colmap's scene mapping under load: a folder of two rendered scenes (as tests/test_retrieval.py builds
it) is matched once, then its scenes are mapped again and again by two processes at once
(`sfmcli.colmap.reconstruct(..., workers=2)`) with busy processes spinning beside them; every round must succeed
and give the models of a one-process mapping to the last bit (one mapper thread, fixed seeds).

    python -m benchmarks.reproduce.mapping_race [--rounds 20] [--busy 2] [--work DIR]

Prints one line per round (seconds, models, whether they equal the reference) and a final count of failures.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SPIN = "while True: pass"


def build(work: Path) -> tuple[Path, Path]:
    """The two-scene folder, matched into a database: (database, image root)."""
    from sfmcli import batch
    from sfmcli.colmap import ColmapOptions, image_root, run_colmap
    from sfmcli.pipeline import MatchConfig
    from sfmcli.synth.render import render_scene, write_scene

    for seed, scene in enumerate("ab"):
        write_scene(render_scene(seed, num_views=6, image_size=(320, 240), max_rotation_deg=20), work / f"s{scene}")
        (work / "images").mkdir(exist_ok=True)
        (work / f"s{scene}" / "images").rename(work / "images" / scene)
    run_colmap([work / "images"], work / "out", MatchConfig(prune=False, max_keypoints=1000),
               ColmapOptions(pairs="retrieval:3+sequential:1", recursive=True, cache_dir=str(work / "cache")))
    return work / "out" / "database.db", image_root(batch.collect_images([work / "images"], recursive=True)[0],
                                                    work / "links")


def model_bytes(models: dict) -> dict:
    """Per model index, its registered images' poses and its points, as bytes, for a bit-exact comparison."""
    return {k: (sorted((i.name, i.cam_from_world().matrix().tobytes()) for i in m.images.values() if i.has_pose),
                sorted(p.xyz.tobytes() for p in m.points3D.values())) for k, m in models.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--busy", type=int, default=2, help="Spinning processes beside the mapping.")
    parser.add_argument("--work", type=Path, default=None)
    args = parser.parse_args(argv)
    from sfmcli.colmap import reconstruct

    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        db, root = build(work)
        reference, _ = reconstruct(db, root, work / "ref", min_model_size=3)
        want = model_bytes(reference)
        print(f"reference: {len(reference)} models from one process", flush=True)
        spinners = [subprocess.Popen([sys.executable, "-c", SPIN]) for _ in range(args.busy)]
        failures = 0
        try:
            for k in range(args.rounds):
                start = time.perf_counter()
                try:
                    models, _ = reconstruct(db, root, work / f"r{k}", min_model_size=3, workers=2)
                    same = model_bytes(models) == want
                    note = f"{len(models)} models, {'equal' if same else 'DIFFERENT'}"
                except Exception as exc:  # noqa: BLE001 - a failed round is what the soak counts
                    same, note = False, f"FAILED: {type(exc).__name__}: {exc}"
                failures += not same
                print(f"round {k + 1}: {time.perf_counter() - start:.1f} s, {note}", flush=True)
        finally:
            for p in spinners:
                p.kill()
                p.wait()
        print(f"{failures} of {args.rounds} rounds failed or differed ({args.busy} busy processes beside them)")
        return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
