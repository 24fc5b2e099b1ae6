"""The SLURM array recipe of the match-pairs documentation, run for real: a stand-in scheduler starts one
process per array task, exactly as the script says (its environment: SLURM_ARRAY_TASK_ID, SLURM_CPUS_PER_TASK,
SCRATCH), two at a time; the recipe's merge line then gives the same files as one unsharded process."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from sfmcli.datasets.pairs import read_pairs
from sfmcli.synth.render import render_scene, write_scene
from tests.test_match_pairs import assert_same_files

ROOT = Path(__file__).resolve().parents[1]


def find_recipe() -> str:
    """The ```bash block with '#SBATCH --array' and its merge line ('# then: ...') in README.md or docs/."""
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]:
        if doc.is_file():
            for block in re.findall(r"```bash\n(.*?)```", doc.read_text(), re.S):
                if "#SBATCH --array" in block and "# then: sfmcli match-pairs --merge" in block:
                    return block
    pytest.fail("no SLURM array recipe (a bash block with '#SBATCH --array') in README.md or docs/")


def run_array(script: Path, tasks: range, cwd: Path, env: dict, parallel: int = 2) -> None:
    """Start `script` once per array task, `parallel` at a time, as sbatch --array would; each must succeed."""
    running: list[tuple[int, subprocess.Popen]] = []
    for task in [*tasks, None]:
        while running and (task is None or len(running) >= parallel):
            t, proc = running.pop(0)
            out, err = proc.communicate(timeout=300)
            assert proc.returncode == 0, f"array task {t}: {err}"
        if task is not None:
            running.append((task, subprocess.Popen(
                ["bash", str(script)], cwd=cwd, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                env={**env, "SLURM_ARRAY_TASK_ID": str(task), "SLURM_ARRAY_TASK_COUNT": str(len(tasks))})))


@pytest.mark.slow
def test_slurm_array_recipe_merges_to_one_process(tmp_path):
    recipe = find_recipe()
    first, last = map(int, re.search(r"#SBATCH[^\n]*--array=(\d+)-(\d+)", recipe).groups())
    merge = re.search(r"# then: (sfmcli match-pairs --merge[^\n]*)", recipe).group(1)
    write_scene(render_scene(2, num_views=5, image_size=(320, 240), max_rotation_deg=20), tmp_path)
    (tmp_path / "pairs.txt").write_text("".join(f"{p.name0} {p.name1}\n"
                                                for p in read_pairs(tmp_path / "pairs_with_gt.txt")))
    (tmp_path / "shards").mkdir()
    script = tmp_path / "array.sh"
    script.write_text(recipe)
    # one CPU per task (the stand-in's grant; the recipe asks for more), sfmcli from this interpreter's venv
    env = {**os.environ, "SLURM_CPUS_PER_TASK": "1", "SCRATCH": str(tmp_path / "scratch"),
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    run_array(script, range(first, last + 1), tmp_path, env)
    shards = sorted((tmp_path / "shards").glob("matches-*.h5"))
    assert len([s for s in shards if not s.name.endswith("-features.h5")]) == last - first + 1
    res = subprocess.run(["bash", "-c", merge], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "Merged 10 pairs" in res.stdout, res.stdout
    # the same job in one process
    res = subprocess.run(["sfmcli", "match-pairs", "--pairs", "pairs.txt", "--images", "images/", "--output",
                          "one.h5", "--workers", "1", "--cache-dir", str(tmp_path / "scratch" / "one-cache"), "-q"],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert_same_files(tmp_path / "matches.h5", tmp_path / "one.h5")
    assert_same_files(tmp_path / "matches-features.h5", tmp_path / "one-features.h5")
