"""Kill -9 soak, short version: every resumable command is SIGKILLed 5 times at seeded random moments and
resumed; every file a killed run left must pass its reader, and the completed output must equal an
uninterrupted run's (tests/soak.py; `python -m benchmarks.reproduce.soak` runs 20 kills per command)."""

from __future__ import annotations

import zlib

import pytest

from tests.soak import COMMANDS, soak

KILLS = 5


@pytest.mark.soak
@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_kill_and_resume_equals_an_uninterrupted_run(name, tmp_path):
    result = soak(COMMANDS[name], tmp_path, KILLS, seed=zlib.crc32(name.encode()))
    assert result.kills == KILLS and result.completed >= 1
    assert result.starts == result.kills + result.completed
