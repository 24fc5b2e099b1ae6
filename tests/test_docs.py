"""The documents cannot drift from the code: every bash and Python block of README.md and docs/ runs (in a
fresh folder per document, blocks in order, with `examples/` at hand), unless the line before it says
`<!-- doc-test: skip REASON -->`; `<!-- doc-test: expect "label" ... -->` also compares those rows of the
printed summary with the `text` block that follows. No block may use a deprecated spelling. The ci:install
and ci:test blocks are CI's own. Every relative link and anchor of the documents must resolve."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RUN_DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
LINK_DOCS = [*RUN_DOCS, ROOT / "weights" / "README.md", ROOT / "benchmarks" / "README.md"]
FENCE = re.compile(r"^```(\w*)\s*$")
MARKER = re.compile(r"^<!--\s*(.*?)\s*-->$")


@dataclass
class Block:
    doc: Path
    line: int  # 1-based line of the opening fence
    lang: str
    code: str
    marker: str | None  # the HTML comment on the line before the fence, if any
    expected: str | None = None  # the text block that follows an expect marker


def blocks(doc: Path) -> list[Block]:
    """The fenced blocks of `doc`, with the marker before each and the text block after each."""
    lines = doc.read_text().splitlines()
    found: list[Block] = []
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        start = i
        i += 1
        while i < len(lines) and lines[i].strip() != "```":
            i += 1
        prev = next((lines[j].strip() for j in range(start - 1, -1, -1) if lines[j].strip()), "")
        marker = MARKER.match(prev)
        found.append(Block(doc, start + 1, m.group(1), "\n".join(lines[start + 1:i]) + "\n",
                           marker.group(1) if marker else None))
        i += 1
    for a, b in zip(found, found[1:], strict=False):
        if b.lang == "text":
            a.expected = b.code
    return found


def runnable() -> list:
    params = []
    for doc in RUN_DOCS:
        for b in blocks(doc):
            if b.lang not in ("bash", "python"):
                continue
            name = f"{b.doc.relative_to(ROOT)}:{b.line}"
            marks = []
            if b.marker and b.marker.startswith("ci:"):
                marks = [pytest.mark.skip(reason=f"{b.marker}: CI runs it")]
            elif b.marker and b.marker.startswith("doc-test: skip"):
                reason = b.marker.removeprefix("doc-test: skip").strip()
                assert reason, f"{name}: a skip marker needs a reason"
                marks = [pytest.mark.skip(reason=reason)]
            params.append(pytest.param(b, id=name, marks=marks))
    return params


def summary_rows(text: str) -> dict[str, str]:
    """Label -> value of the rows of a printed summary table (`│ label │ value │`)."""
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.split("│")[1:-1]]
        if len(cells) == 2 and cells[0]:
            rows[cells[0]] = cells[1]
    return rows


@pytest.fixture(scope="module")
def workdirs(tmp_path_factory) -> dict[Path, Path]:
    """One working folder per document (created on first use), with examples/ linked in."""

    class Dirs(dict):
        def __missing__(self, doc: Path) -> Path:
            d = tmp_path_factory.mktemp(doc.stem)
            (d / "examples").symlink_to(ROOT / "examples")
            self[doc] = d
            return d

    return Dirs()


@pytest.mark.parametrize("block", runnable())
def test_block_runs(block: Block, workdirs: dict[Path, Path]) -> None:
    cwd = workdirs[block.doc]
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
           "PYTHONPATH": str(ROOT)}
    cmd = ["bash", "-euo", "pipefail", "-c", block.code] if block.lang == "bash" else [sys.executable, "-c", block.code]
    res = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, f"exit {res.returncode}\n{res.stdout[-2000:]}\n{res.stderr[-2000:]}"
    assert "deprecated" not in res.stderr.lower(), f"the documents use a deprecated spelling:\n{res.stderr[-2000:]}"
    if block.marker and block.marker.startswith("doc-test: expect"):
        assert block.expected is not None, "an expect marker needs a text block after the code block"
        labels = shlex.split(block.marker.removeprefix("doc-test: expect"))
        want, got = summary_rows(block.expected), summary_rows(res.stdout)
        for label in labels:
            assert label in want, f"{label!r} is not in the documented output"
            assert got.get(label) == want[label], f"{label}: documented {want[label]!r}, printed {got.get(label)!r}"


def anchors(doc: Path) -> set[str]:
    """GitHub's anchors of the headings of `doc`."""
    out = set()
    in_code = False
    for line in doc.read_text().splitlines():
        if FENCE.match(line) or line.strip() == "```":
            in_code = not in_code
        elif not in_code and line.startswith("#"):
            title = line.lstrip("#").strip().lower()
            out.add(re.sub(r"[^\w\- ]", "", title).replace(" ", "-"))
    return out


@pytest.mark.parametrize("doc", LINK_DOCS, ids=lambda d: str(d.relative_to(ROOT)))
def test_links_resolve(doc: Path) -> None:
    text = re.sub(r"```.*?```", "", doc.read_text(), flags=re.S)
    bad = []
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target):
            continue
        path, _, anchor = target.partition("#")
        dest = (doc.parent / path).resolve() if path else doc
        if not dest.exists():
            bad.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            bad.append(f"{target}: no such heading")
    assert not bad, f"{doc.relative_to(ROOT)}: " + "; ".join(bad)


# command pages whose options table (| `--option ...` | default | meaning |) is checked against --help
OPTION_PAGES = {"bench.md": ["bench"], "match.md": ["match"]}


def _documented_defaults(page: Path) -> dict[str, str]:
    """{--option: documented default} of the rows of a page's options table with one option and a plain default."""
    out = {}
    for line in page.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and cells[0].startswith("`--"):
            options = re.findall(r"`(--[\w-]+)", cells[0])
            if len(options) == 1:
                out[options[0]] = cells[1].strip("`")
    return out


@pytest.mark.parametrize("page", sorted(OPTION_PAGES))
def test_option_tables_give_the_defaults_of_help(page: str) -> None:
    """Where a command page's options table states a default that is a plain value, it is the option's default."""
    import click

    from sfmcli.cli import cli

    cmd = cli
    for name in OPTION_PAGES[page]:
        cmd = cmd.get_command(click.Context(cmd), name)
    params = {max(p.opts, key=len): p for p in cmd.params if isinstance(p, click.Option)}
    checked, ctx = 0, click.Context(cmd)
    for option, doc_default in _documented_defaults(ROOT / "docs" / "commands" / page).items():
        p = params.get(option.split("/")[0])
        assert p is not None, f"{page} documents {option}, which `sfmcli {' '.join(OPTION_PAGES[page])}` lacks"
        default = p.get_default(ctx)
        default = None if type(default).__name__ == "Sentinel" else default  # click 8.3's UNSET: no default
        want = ("on" if default else "off") if p.is_flag else "none" if default is None else str(default)
        if doc_default in ("on", "off", "none") or re.fullmatch(r"[\w.,+-]+", doc_default):
            assert doc_default == want, f"{page}: {option} documented default {doc_default!r}, --help {want!r}"
            checked += 1
    assert checked >= 5
