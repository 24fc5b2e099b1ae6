"""The mean of several checkpoints of one run (stochastic weight averaging over snapshots): every floating-point
tensor of the model (weights and BatchNorm running statistics) averaged, integer buffers and everything else taken
from the last one. The result is a training checkpoint that `validate_checkpoint.sh` and `export_weights` read.

    python -m benchmarks.training.average_checkpoints OUT.pt SNAP1.pt SNAP2.pt ...
"""

from __future__ import annotations

import argparse

import torch

from sfmcli.io import atomic_write
from sfmcli.pruner import read_checkpoint


def average(paths: list[str]) -> dict:
    """The checkpoint of `paths[-1]` with its model replaced by the mean of all of theirs; "averaged_steps" lists
    the steps averaged."""
    ckpts = [read_checkpoint(p) for p in paths]
    keys = ckpts[-1]["model"].keys()
    if any(c["model"].keys() != keys or c["config"] != ckpts[-1]["config"] for c in ckpts):
        raise SystemExit("Error: the checkpoints are not of one model (their configs or tensors differ)")
    model = {}
    for k in keys:
        last = ckpts[-1]["model"][k]
        model[k] = (torch.stack([c["model"][k].double() for c in ckpts]).mean(0).to(last.dtype)
                    if last.is_floating_point() else last)
    return {**ckpts[-1], "model": model, "averaged_steps": [int(c["step"]) for c in ckpts]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out")
    parser.add_argument("checkpoints", nargs="+")
    args = parser.parse_args()
    out = average(args.checkpoints)
    with atomic_write(args.out) as tmp:
        torch.save(out, tmp)
    print(f"{args.out}: the mean of steps {', '.join(map(str, out['averaged_steps']))}")


if __name__ == "__main__":
    main()
