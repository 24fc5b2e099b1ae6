"""The long kill -9 soak: every resumable command of tests/soak.py SIGKILLed --kills times (20) at seeded
random moments and resumed; prints, per command, kills survived, starts, completed runs compared with an
uninterrupted one, and wall time. Usage: python -m benchmarks.reproduce.soak [--kills 20] [--only NAME] [--work DIR]"""

from __future__ import annotations

import argparse
import tempfile
import zlib
from pathlib import Path

from tests.soak import COMMANDS, soak


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=20)
    parser.add_argument("--only", action="append", choices=sorted(COMMANDS), help="Soak only this command.")
    parser.add_argument("--work", type=Path, default=None, help="Work folder (default: a temporary one).")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        print(f"{'command':<20} {'kills':>5} {'starts':>6} {'completed':>9} {'seconds':>8}", flush=True)
        for name in args.only or sorted(COMMANDS):
            r = soak(COMMANDS[name], work / name.replace(" ", "-"), args.kills, seed=zlib.crc32(name.encode()))
            print(f"{r.name:<20} {r.kills:>5} {r.starts:>6} {r.completed:>9} {r.seconds:>8.1f}", flush=True)


if __name__ == "__main__":
    main()
