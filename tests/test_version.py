"""The version is stated once per place it must appear: the package, `sfmcli --version`, pyproject and the
changelog's newest release agree."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import sfmcli

ROOT = Path(__file__).resolve().parents[1]


def test_version_everywhere():
    proc = subprocess.run([sys.executable, "-m", "sfmcli", "--version"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.strip() == f"sfmcli, version {sfmcli.__version__}"
    assert re.search(r'^version = "(.+)"$', (ROOT / "pyproject.toml").read_text(), re.M)[1] == sfmcli.__version__
    releases = re.findall(r"^## \[(\d[^\]]*)\] - (\d{4}-\d{2}-\d{2})$", (ROOT / "CHANGELOG.md").read_text(), re.M)
    assert releases[0][0] == sfmcli.__version__ == "0.2.0"
    assert [date for _, date in releases] == sorted((date for _, date in releases), reverse=True)
