"""One convention for every command (docs/reliability.md, "One CLI convention"): walks every Click command of
`sfmcli` and checks help text, choices, on/off pairs, -o/--output, -q/--quiet and shared defaults."""

from __future__ import annotations

import subprocess
import sys

import click
import pytest

from sfmcli.cli import cli

# options whose values are a fixed set: a click.Choice wherever they appear (shown in --help)
FIXED_SETS = {"--device", "--geometry", "--camera-mode", "--camera-model", "--mapper", "--verify", "--estimator",
              "--precision", "--sift-keep", "--variant", "--layout", "--cluster-order"}
# commands that write an output (a folder or file) over time: -o/--output
WRITERS = {"colmap", "match-pairs", "dataset from-model", "synth scene", "synth hpatches", "synth dataset", "train",
           "pairs retrieval"}
# one name, different settings (a pairing, a pairs file, a number of pairs): no shared default
DIFFERENT_SETTINGS = {"--pairs", "--images", "--features", "--weights", "--sequences", "--json", "--plot", "--train",
                      "--max-rotation"}
# the same setting with another default, and why (docs/reliability.md says the same)
OTHER_DEFAULTS = {
    "--max-keypoints": "colmap takes COLMAP's 8192, hpatches-eval the HPatches protocol's 4000",
    "--rootsift": "colmap uses COLMAP's RootSIFT",
    "--mutual": "colmap uses COLMAP's cross-check",
    "--sift-contrast": "colmap uses COLMAP's peak threshold",
    "--sift-keep": "colmap keeps COLMAP's largest scales",
    "--threshold": "colmap takes COLMAP's 4 px, hpatches-eval the homography protocol's 3 px",
    "--ratio": "hpatches-eval uses plain NN, as the HPatches protocol",
    "--workers": "auto for the pair matchers; 2 data or rendering processes elsewhere",
    "--cache-dir": "colmap keeps its cache in its output folder; evaluations default to none",
    "--geometry": "colmap has auto (COLMAP's per-pair rule), which a single pair has no use for",
}


def _commands(group: click.Group = cli, prefix: str = "") -> list[tuple[str, click.Command]]:
    ctx = click.Context(group)
    out = []
    for name in group.list_commands(ctx):
        cmd = group.get_command(ctx, name)
        full = f"{prefix}{name}"
        if isinstance(cmd, click.Group):
            out += _commands(cmd, f"{full} ")
        else:
            out.append((full, cmd))
    return out


COMMANDS = _commands()


def _options(cmd: click.Command) -> list[click.Option]:
    return [p for p in cmd.params if isinstance(p, click.Option) and not p.hidden and p.name != "help"]


def _long(p: click.Option) -> str:
    return max(p.opts, key=len)


def test_the_walk_finds_every_command():
    names = {n for n, _ in COMMANDS}
    assert {"match", "colmap", "match-pairs", "train", "bench", "synth dataset", "dataset from-model"} <= names


@pytest.mark.parametrize("name, cmd", COMMANDS, ids=[n for n, _ in COMMANDS])
def test_every_option_follows_the_convention(name, cmd):
    for p in _options(cmd):
        opt = _long(p)
        assert p.help, f"{name} {opt}: no help text"
        if opt in FIXED_SETS:
            assert isinstance(p.type, click.Choice), f"{name} {opt}: a fixed set of values but not a click.Choice"
        if p.is_flag and not p.secondary_opts:
            assert not opt.startswith("--no-"), f"{name} {opt}: an on/off setting is a --x/--no-x pair"
        if opt == "--quiet":
            assert "-q" in p.opts, f"{name}: --quiet without -q"
        if opt == "--output":
            assert "-o" in p.opts, f"{name}: --output without -o"
    if name in WRITERS:
        assert any(_long(p) == "--output" for p in _options(cmd)), f"{name}: its output is not -o/--output"


def test_a_setting_has_one_default_and_one_form_everywhere():
    seen: dict[str, tuple[str, object, bool]] = {}
    for name, cmd in COMMANDS:
        for p in _options(cmd):
            opt = _long(p)
            if opt in DIFFERENT_SETTINGS or p.deprecated:
                continue
            form = (p.is_flag, bool(p.secondary_opts), type(p.type).__name__)
            value = None if p.default is click.core.UNSET else p.default  # no default given: None
            if opt not in seen:
                seen[opt] = (name, value, form)
                continue
            first, default, first_form = seen[opt]
            assert form == first_form, f"{opt}: {first} has {first_form}, {name} {form}"
            if opt not in OTHER_DEFAULTS:
                assert value == default, f"{opt}: default {default!r} in {first}, {value!r} in {name}"


def test_an_old_spelling_works_with_one_deprecation_line(tmp_path):
    res = subprocess.run([sys.executable, "-m", "sfmcli", "synth", "scene", str(tmp_path / "s"), "--views", "2",
                          "--size", "64x48"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert [line for line in res.stderr.splitlines() if "deprecated" in line] == \
        ["DeprecationWarning: The argument 'OUT' is deprecated. give it as -o/--output"]
    assert (tmp_path / "s" / "cameras.txt").is_file()


def test_help_and_version_never_import_torch():
    """`sfmcli --help`, `--version` and every command's --help load without torch (1-5 s of a cold process)."""
    args = [["--help"], ["--version"]] + [[*name.split(), "--help"] for name, _ in COMMANDS]
    code = ("import sys; from sfmcli.cli import run\n"
            f"for a in {args!r}:\n"
            "    assert run(a) == 0, a\n"
            "assert 'torch' not in sys.modules, 'torch imported'")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]


@pytest.mark.parametrize("args", [["match", "--no-such-option"], ["colmap"], ["pairs", "retrieval", "-k", "3"],
                                  ["pose-eval", "--ratio", "x"], ["nope"]])
def test_usage_mistakes_are_one_error_line_and_exit_2(args):
    proc = subprocess.run([sys.executable, "-m", "sfmcli", *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: ") and "--help" in lines[0], proc.stderr
