"""Every code block in README.md and docs/*.md runs, and docs/cli.md matches ``--help``.

Rules, so a skip is always visible and says why:

* ```python blocks of one file run in order in one namespace; ```bash / ```sh
  / ```console blocks run their commands with bash. Both run in one scratch
  folder per file that holds a link to the shipped ``fixtures/``, so relative
  paths like ``fixtures/kitti`` and ``shards/`` work as in a fresh clone.
* ``<!-- no-run: REASON -->`` on the line before a block skips it with REASON
  (e.g. it opens a window). ``<!-- requires: torch -->`` skips it when the
  module is not installed; a python block that imports torch gets that
  requirement by itself. ``<!-- requires: wod-segment -->`` links the shared
  Waymo conformance segment into the scratch folder as ``segment.tfrecord``
  and ``segments/segment.tfrecord`` (skipped, or failed under
  ``RANGEKIT_REQUIRE_SHARED=1``, where the shared data is missing).
* In shell blocks, ``pip install ...`` steps are not run (these tests run in
  an environment where rangekit is installed already) and ``pytest`` steps
  are not run (they would run this suite inside itself); the other steps of
  the same line are.
* Other fences (``text``, ``json``, no language) are output, not code.
"""
from __future__ import annotations

import importlib.util
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from conftest import require_shared

REPO = Path(__file__).resolve().parents[1]
DOC_FILES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
PYTHON = ("python", "py", "python3")
SHELL = ("bash", "sh", "shell", "console")
FENCE = re.compile(r"^(\s*)```(\S*)\s*$")
MARK = re.compile(r"<!--\s*(no-run|requires)\s*:\s*(.*?)\s*-->")
NOT_RUN = (re.compile(r"^pip3?\s+install\b"), re.compile(r"^(python3?\s+-m\s+)?pytest\b"))
COMMAND_TIMEOUT_S = 300
WOD_SEGMENT = "wod-segment"
"""A ``requires:`` value naming data, not a module: the shared Waymo segment."""


@dataclass
class Block:
    path: Path
    line: int
    lang: str
    code: str
    no_run: str | None = None
    requires: list[str] = field(default_factory=list)

    @property
    def id(self) -> str:
        return f"{self.path.relative_to(REPO)}:{self.line}"


def parse_blocks(path: Path) -> list[Block]:
    """The python and shell blocks of a markdown file, with their markers."""
    lines = path.read_text().splitlines()
    blocks, i = [], 0
    while i < len(lines):
        match = FENCE.match(lines[i])
        if not match:
            i += 1
            continue
        indent, lang = match.group(1), match.group(2).lower()
        start, body = i, []
        i += 1
        while i < len(lines) and lines[i].strip() != "```":
            body.append(lines[i][len(indent) :] if lines[i].startswith(indent) else lines[i])
            i += 1
        i += 1
        if lang not in PYTHON + SHELL:
            continue
        kind = "python" if lang in PYTHON else "console" if lang == "console" else "shell"
        block = Block(path, start + 1, kind, "\n".join(body) + "\n")
        previous = next((lines[j] for j in range(start - 1, -1, -1) if lines[j].strip()), "")
        for kind, value in MARK.findall(previous):
            if kind == "no-run":
                block.no_run = value or "marked no-run"
            else:
                block.requires += [m.strip() for m in value.split(",") if m.strip()]
        if block.lang == "python" and re.search(r"^\s*(import|from)\s+torch\b", block.code, re.M) and "torch" not in block.requires:
            block.requires.append("torch")
        blocks.append(block)
    return blocks


def shell_steps(code: str, console: bool = False) -> list[str]:
    """The commands of a shell block: continuation lines joined, comments dropped, split at &&.

    In a ``console`` block only ``$ `` lines are commands (the rest is their output).
    """
    joined = re.sub(r"\s*\\\n\s*", " ", code)
    steps = []
    for line in joined.splitlines():
        line = line.strip()
        if console and not line.startswith("$ "):
            continue
        if line.startswith("$ "):
            line = line[2:]
        if not line or line.startswith("#"):
            continue
        steps += [s.strip() for s in line.split("&&") if s.strip()]
    return steps


ALL_BLOCKS = [b for path in DOC_FILES for b in parse_blocks(path)]
_WORKDIRS: dict[Path, Path] = {}
_NAMESPACES: dict[Path, dict] = {}


def workdir_for(path: Path, factory: pytest.TempPathFactory) -> Path:
    if path not in _WORKDIRS:
        work = factory.mktemp(path.stem)
        for name in ("fixtures", "docs"):
            (work / name).symlink_to(REPO / name, target_is_directory=True)
        _WORKDIRS[path] = work
        _NAMESPACES[path] = {"__name__": "__doc__"}
    return _WORKDIRS[path]


@pytest.mark.parametrize("block", ALL_BLOCKS, ids=[b.id for b in ALL_BLOCKS])
def test_doc_block_runs(block: Block, tmp_path_factory, monkeypatch):
    if block.no_run:
        pytest.skip(f"{block.id} marked no-run: {block.no_run}")
    missing = [m for m in block.requires if m != WOD_SEGMENT and importlib.util.find_spec(m) is None]
    if missing:
        pytest.skip(f"{block.id} needs {', '.join(missing)}, which is not installed")
    work = workdir_for(block.path, tmp_path_factory)
    if WOD_SEGMENT in block.requires:
        segment = require_shared("waymo/segment.tfrecord")
        for link in (work / "segment.tfrecord", work / "segments" / "segment.tfrecord"):
            link.parent.mkdir(exist_ok=True)
            if not link.exists():
                link.symlink_to(segment)
    monkeypatch.chdir(work)
    if block.lang == "python":
        exec(compile(block.code, block.id, "exec"), _NAMESPACES[block.path])
        return
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    for step in shell_steps(block.code, console=block.lang == "console"):
        if any(p.match(step) for p in NOT_RUN):
            continue
        run = subprocess.run(
            ["bash", "-c", step], cwd=work, env=env, capture_output=True, text=True, timeout=COMMAND_TIMEOUT_S
        )
        assert run.returncode == 0, f"{block.id}: `{step}` exited {run.returncode}\n{run.stdout}\n{run.stderr}"


def test_every_doc_block_is_found():
    """The parser sees the README's commands and the docs' python blocks (guards against a broken parser)."""
    readme = [b for b in ALL_BLOCKS if b.path.name == "README.md"]
    assert any(b.lang in ("shell", "console") and "rangekit" in b.code for b in readme)
    assert any(b.lang == "python" for b in readme)
    steps = shell_steps("pip install . && rangekit a \\\n  --b c\n# note\n$ rangekit d\n")
    assert steps == ["pip install .", "rangekit a --b c", "rangekit d"]
    assert [bool(any(p.match(s) for p in NOT_RUN)) for s in steps] == [True, False, False]
    assert shlex.split(steps[1]) == ["rangekit", "a", "--b", "c"]
    assert shell_steps("$ rangekit info shards/\nframes  2\n", console=True) == ["rangekit info shards/"]


def test_cli_reference_is_in_step_with_help():
    sys.path.insert(0, str(REPO / "docs"))
    try:
        import gen_cli
    finally:
        sys.path.remove(str(REPO / "docs"))
    written = (REPO / "docs" / "cli.md").read_text()
    assert written == gen_cli.render(), "docs/cli.md is out of date with --help: run `python docs/gen_cli.py`"


LINK = re.compile(r"\[[^\]]*\]\(([^)#\s]+)(?:#[^)]*)?\)")


@pytest.mark.parametrize("path", DOC_FILES, ids=[str(p.relative_to(REPO)) for p in DOC_FILES])
def test_relative_links_resolve(path):
    """Every relative link of a page points at a file of the repository."""
    broken = [
        target
        for target in LINK.findall(path.read_text())
        if "://" not in target and not target.startswith("mailto:") and not (path.parent / target).exists()
    ]
    assert not broken, f"{path.relative_to(REPO)} links to missing files: {broken}"
