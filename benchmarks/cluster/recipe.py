"""The cluster path of docs/cluster.md, run on a real SLURM (benchmarks/cluster/slurm.sh start): retrieval pairs,
an `sbatch --array` job of `match-pairs --shard i/n --colmap` with a shared cache, `--merge`, `colmap --matches`;
against it, the single-machine `colmap --pairs FILE` on the same pairs; then the same array job with one task
killed (SIGKILL) part-way and requeued (`scontrol requeue`), whose merged files must equal the uninterrupted ones.

    python -m benchmarks.cluster.recipe --photos ../shared/data/train_photos --collections fox,monstree,saharov
        --work DIR [--k 5] [--shards 4] [--kill-after 120] [--json OUT]

Prints the wall time of each step and the comparison; exits 1 when a comparison fails.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

from sfmcli.batch import collect_images

SFMCLI = [sys.executable, "-m", "sfmcli"]


def sh(*args: str, cwd: Path | None = None) -> str:
    """Run a command (its stdout), failing loudly with its stderr."""
    proc = subprocess.run(list(args), cwd=cwd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: exit {proc.returncode}\n{proc.stderr[-3000:]}")
    return proc.stdout


def slurm_running() -> bool:
    """Whether sbatch exists and a controller answers."""
    try:
        return subprocess.run(["sinfo", "-h"], capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def array_script(work: Path, shards: int, extra: str = "") -> Path:
    """The array job of docs/cluster.md: task i matches shard i/shards of work/pairs.txt into work/shards<extra>/,
    with the feature cache work/cache<extra> that the tasks share."""
    script = work / f"match{extra}.sbatch"
    script.write_text(f"""#!/bin/bash
#SBATCH --job-name=sfmcli-match
#SBATCH --array=0-{shards - 1}
#SBATCH --cpus-per-task=1
#SBATCH --output={work}/logs/%A_%a.out
#SBATCH --requeue
{sys.executable} -m sfmcli match-pairs --pairs {work}/pairs.txt --images {work}/photos \\
    -o {work}/shards{extra}/shard$SLURM_ARRAY_TASK_ID.h5 --shard $SLURM_ARRAY_TASK_ID/{shards} --colmap \\
    --cache-dir {work}/cache{extra} --workers 1 -q
""")
    (work / "logs").mkdir(exist_ok=True)
    (work / f"shards{extra}").mkdir(exist_ok=True)
    return script


def submit(script: Path) -> str:
    """sbatch the script (parsable output); its job id."""
    return sh("sbatch", "--parsable", str(script)).strip().split(";")[0]


def wait(job: str, outputs: list[Path] | None = None, timeout: float = 3600) -> None:
    """Until no task of `job` is pending or running; every task must have COMPLETED (where accounting records it)
    and written its output of `outputs`."""
    start = time.monotonic()
    while sh("squeue", "-h", "-j", job).strip():
        if time.monotonic() - start > timeout:
            raise RuntimeError(f"job {job} still running after {timeout} s")
        time.sleep(2)
    states = sh("sacct", "-n", "-X", "-j", job, "-o", "JobID,State") if _has_accounting() else ""
    if states and any(s != "COMPLETED" for s in re.findall(r"\s(\w+)\s*$", states, re.M)):
        raise RuntimeError(f"job {job}: {states}")
    missing = [p for p in outputs or [] if not p.is_file()]
    if missing:
        raise RuntimeError(f"job {job} finished without {missing[0]} (see its log in the work folder's logs/)")


def _has_accounting() -> bool:
    return subprocess.run(["sacct", "-n", "-X"], capture_output=True).returncode == 0


def kill_and_requeue(job: str, task: int, work: Path, extra: str, chunk_wait: float = 120.0) -> dict:
    """SIGKILL array task `task` of `job` part-way, then requeue it: once its journal holds a chunk of finished
    pairs, or `chunk_wait` s after the task began matching (a short shard may journal nothing before it ends)."""
    partial = work / f"shards{extra}" / f"shard{task}.h5.partial"
    output = work / f"shards{extra}" / f"shard{task}.h5"
    began = None
    while True:
        chunks = list(partial.glob("chunk-*.npz")) if partial.is_dir() else []
        if began is None and (partial / "settings.json").is_file():
            began = time.monotonic()
        if chunks or (began is not None and time.monotonic() - began > chunk_wait):
            break
        if output.exists():
            raise RuntimeError(f"array task {task} finished before it could be killed: give it more pairs")
        time.sleep(0.5)
    sh("scancel", "--signal=KILL", "--full", f"{job}_{task}")
    while sh("squeue", "-h", "-t", "RUNNING", "-j", f"{job}_{task}").strip():
        time.sleep(1)
    time.sleep(2)
    sh("scontrol", "requeue", f"{job}_{task}")
    # slurmctld holds a requeued job back for a while (its begin time): release it now
    subprocess.run(["scontrol", "update", f"JobId={job}_{task}", "StartTime=now"], capture_output=True)
    return {"killed_task": task, "journal_chunks_at_kill": len(chunks), "output_before_requeue": output.exists()}


def same_h5(a: Path, b: Path) -> bool:
    """Whether two hloc HDF5 files hold the same groups, datasets and attributes."""
    import h5py
    import numpy as np

    def items(path: Path) -> dict:
        out = {}
        with h5py.File(path, "r") as f:
            f.visititems(lambda name, obj: out.__setitem__(name, (np.asarray(obj) if isinstance(obj, h5py.Dataset)
                                                                  else None, dict(obj.attrs))))
        return out

    x, y = items(a), items(b)
    if x.keys() != y.keys():
        return False
    for key in x:
        (da, aa), (db, ab) = x[key], y[key]
        if (da is None) != (db is None) or (da is not None and not np.array_equal(da, db)):
            return False
        if aa.keys() != ab.keys() or any(not np.array_equal(aa[k], ab[k]) for k in aa):
            return False
    return True


def compare_models(single: Path, cluster: Path) -> dict:
    """The databases' verified pairs and inlier matches, and the registered images of both runs."""
    import numpy as np

    from sfmcli.colmap import database_contents

    a, b = database_contents(single / "database.db"), database_contents(cluster / "database.db")
    ga, gb = a["two_view_geometries"], b["two_view_geometries"]
    same_inliers = ga.keys() == gb.keys() and all(np.array_equal(ga[k][1], gb[k][1]) for k in ga)
    sa, sb = (json.loads((p / "summary.json").read_text()) for p in (single, cluster))
    return {"verified_pairs": [len(ga), len(gb)], "same_verified_pairs_and_inliers": bool(same_inliers),
            "registered": [sa["registered_images_total"], sb["registered_images_total"]],
            "same_registered": sa["registered_images_total"] == sb["registered_images_total"]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--photos", required=True)
    parser.add_argument("--collections", required=True, help="Comma-separated sub-folders of --photos.")
    parser.add_argument("--work", required=True, type=Path)
    parser.add_argument("--k", type=int, default=5)
    parser.add_argument("--shards", type=int, default=4)
    parser.add_argument("--kill-after", type=float, default=120.0,
                        help="Seconds after the killed task began matching at which it is killed if it has not "
                             "journaled a chunk of pairs by then.")
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    if not slurm_running():
        parser.error("no SLURM controller answers (start one: bash benchmarks/cluster/slurm.sh start)")
    work = args.work.resolve()
    photos = work / "photos"
    photos.mkdir(parents=True, exist_ok=True)
    for name in args.collections.split(","):
        link = photos / name
        if not link.exists():
            link.symlink_to(Path(args.photos).resolve() / name)
    times, report = {}, {}

    def step(name: str, fn):
        t = time.perf_counter()
        out = fn()
        times[name] = round(time.perf_counter() - t, 1)
        print(f"{name}: {times[name]} s", flush=True)
        return out

    step("pairs retrieval", lambda: sh(*SFMCLI, "pairs", "retrieval", str(photos), "-r", "-o", str(work / "pairs.txt"),
                                       "--k", str(args.k), "--cache-dir", str(work / "cache"), "--work-dir",
                                       str(work / "retrieval"), "--workers", "1", "-q"))
    report["photos"] = len(collect_images([photos], recursive=True)[0])
    report["pairs"] = len((work / "pairs.txt").read_text().splitlines())
    script = array_script(work, args.shards)
    shards = [work / "shards" / f"shard{i}.h5" for i in range(args.shards)]
    step("sbatch --array match-pairs", lambda: wait(submit(script), shards))
    step("merge", lambda: sh(*SFMCLI, "match-pairs", "--merge", *map(str, shards), "-o", str(work / "merged.h5")))
    step("colmap --matches", lambda: sh(*SFMCLI, "colmap", str(photos), "-r", "-o", str(work / "cluster"),
                                        "--matches", str(work / "merged.h5"), "-q", "--json",
                                        str(work / "cluster" / "summary.json")))
    step("colmap --pairs (one machine)", lambda: sh(*SFMCLI, "colmap", str(photos), "-r", "-o", str(work / "single"),
                                                    "--pairs", str(work / "pairs.txt"), "--cache-dir",
                                                    str(work / "cache-single"), "-q", "--json",
                                                    str(work / "single" / "summary.json")))
    report.update(compare_models(work / "single", work / "cluster"))
    script2 = array_script(work, args.shards, extra="-killed")

    shards2 = [work / "shards-killed" / f"shard{i}.h5" for i in range(args.shards)]

    def killed_run():
        job = submit(script2)
        report.update(kill_and_requeue(job, 1, work, "-killed", args.kill_after))
        wait(job, shards2)

    step("sbatch --array with a task killed and requeued", killed_run)
    sh(*SFMCLI, "match-pairs", "--merge", *map(str, shards2), "-o", str(work / "merged-killed.h5"))
    report["killed_run_identical"] = all(same_h5(work / a, work / b) for a, b in (
        ("merged.h5", "merged-killed.h5"), ("merged-features.h5", "merged-killed-features.h5")))
    report["times_s"] = times
    print(json.dumps(report, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    ok = report["same_verified_pairs_and_inliers"] and report["same_registered"] and report["killed_run_identical"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
