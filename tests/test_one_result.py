"""One result per input: `sfmcli match --json` (a subprocess) and `match_images` (in this process) give the same
JSON, every match, probability, kept / dropped decision, inlier and pose, on real photos."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sfmcli.pipeline import MatchConfig, match_images

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
PAIRS = {"saharov": ("train_photos/saharov/IMG_3023.jpg", "train_photos/saharov/IMG_3025.jpg"),
         "dsc": ("pairs/DSC_0410.JPG", "pairs/DSC_0411.JPG")}
# what may differ between two runs of the same input: where and when they ran
RUN_FIELDS = ("timings_ms", "versions")


@pytest.mark.parametrize("ratio, prune", [(0.8, "auto"), (1.0, "always")], ids=["ratio0.8-auto", "plain-nn-always"])
@pytest.mark.parametrize("pair", list(PAIRS))
def test_cli_and_api_give_the_same_result(tmp_path, pair, ratio, prune):
    paths = [DATA / p for p in PAIRS[pair]]
    if not all(p.is_file() for p in paths):
        pytest.skip(f"development photos {', '.join(PAIRS[pair])} not found under {DATA}")
    out = tmp_path / "cli.json"
    proc = subprocess.run([sys.executable, "-m", "sfmcli", "match", *map(str, paths), "--ratio", str(ratio),
                           "--prune", prune, "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode in (0, 1) and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    cli = json.loads(out.read_text())
    config = MatchConfig(ratio=ratio, gate=prune == "auto")
    api = json.loads(json.dumps(match_images(*map(str, paths), config).to_json()))
    assert cli["num_matches"] > 50 and (prune == "auto" or cli["prob"] is not None)
    for key in RUN_FIELDS:
        cli.pop(key), api.pop(key)
    differing = sorted(k for k in cli if cli[k] != api[k])
    assert not differing, {k: (cli[k], api[k]) for k in differing if not isinstance(cli[k], list)} or differing


@pytest.mark.parametrize("n", [700, 3000])
def test_the_forward_does_not_depend_on_the_thread_count(n):
    """The shipped pruner gives bit-identical probabilities, kept sets and E with one and with two threads (a
    command's thread count must not change its result)."""
    import numpy as np
    import torch

    from sfmcli.pruner import Pruner

    model = Pruner(device="cpu", precision="fp32").model
    x = torch.from_numpy((np.random.default_rng(n).random((1, n, 4), np.float32) - 0.5) * 0.8)
    before = torch.get_num_threads()
    outs = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            with torch.no_grad():
                outs.append(model({"x": x}))
    finally:
        torch.set_num_threads(before)
    assert torch.equal(outs[0]["prob"], outs[1]["prob"]) and torch.equal(outs[0]["E"], outs[1]["E"])
    assert all(torch.equal(a, b) for a, b in zip(outs[0]["indices"], outs[1]["indices"], strict=True))
