"""Kill -9 soak, short version: every resumable command is SIGKILLed 5 times at seeded random moments and
resumed; every file a killed run left must pass its reader, and the completed output must equal an
uninterrupted run's (tests/soak.py; `python -m benchmarks.reproduce.soak` runs 20 kills per command)."""

from __future__ import annotations

import zlib

import pytest

from tests.soak import COMMANDS, interrupt_soak, soak

KILLS = 5


@pytest.mark.soak
@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_kill_and_resume_equals_an_uninterrupted_run(name, tmp_path):
    result = soak(COMMANDS[name], tmp_path, KILLS, seed=zlib.crc32(name.encode()))
    assert result.kills == KILLS and result.completed >= 1
    assert result.starts == result.kills + result.completed


@pytest.mark.soak
def test_double_ctrl_c_keeps_every_finished_pair(tmp_path):
    """Ctrl-C twice (or Ctrl-C then SIGTERM) during `colmap` matching, twice, each run then resumed: each
    interrupted run says truly how many pairs it kept, never fewer than its bar showed, and the resumed
    database equals an uninterrupted run's (tests/soak.py, interrupt_soak)."""
    result = interrupt_soak(tmp_path, 2, seed=23)
    assert result.interrupts == 2
