"""The fenced command blocks of README.md and docs/*.md, as the doc-block test runs them.

Every ```bash block is a doc block. HTML comments right before its fence say how the test
treats it (they do not render):

    <!-- doc-test: parse-only: WHY -->       commands checked to parse, not run (a GPU, a
                                            cluster, real data the suite does not have)
    <!-- doc-test: setup: COMMAND -->       run first, in the block's workspace (repeatable)
    <!-- doc-test: file: NAME features QUERIES MAP -->   a file the user brings, made by the
    <!-- doc-test: file: NAME pairs QUERIES MAP -->      test: a features file (the oracle's)
                                            or an hloc pairs file for those shards (QUERIES,
                                            MAP: comma-separated shard folders)
    <!-- doc-test: mirror: SOURCE SCENE -->  `p2data download` runs against a mirror on the
                                            loopback address (P2DATA_MIRROR) serving that
                                            scene's archive, made by the test; the block's
                                            data/ starts empty

A block runs in a fresh workspace whose ``data/7scenes/chess`` is a synthetic scene shaped
like the real one (see tests/test_docs.py). Commands run as written but for the training
steps and evaluated pairs, which :func:`shorten` cuts (and the demo's frames per sequence).
"""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
_FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```", re.S | re.M)
_MARK = re.compile(r"<!--\s*doc-test:\s*(.*?)\s*-->", re.S)


@dataclass
class Block:
    path: Path
    line: int
    commands: list[str]
    parse_only: str | None = None
    setup: list[str] = field(default_factory=list)
    files: list[list[str]] = field(default_factory=list)
    mirror: list[list[str]] = field(default_factory=list)

    @property
    def name(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def commands_of(text: str) -> list[str]:
    """A block's commands as the shell gets them: continuation lines joined, comments and
    blank lines dropped (quotes and globs as written)."""
    out, cur = [], ""
    for line in text.splitlines():
        cur += line
        if cur.endswith("\\"):
            cur = cur[:-1] + " "
            continue
        cur = _uncomment(cur).strip()
        if cur:
            out.append(cur)
        cur = ""
    return out


def _uncomment(line: str) -> str:
    """The line without a shell comment (a # at a word's start, outside quotes)."""
    quote = None
    for i, c in enumerate(line):
        if quote:
            quote = None if c == quote else quote
        elif c in "'\"":
            quote = c
        elif c == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i]
    return line


def blocks() -> list[Block]:
    """Every ```bash block of README.md and docs/*.md, with its markers."""
    found = []
    for path in DOCS:
        text = path.read_text()
        for m in _FENCE.finditer(text):
            if m.group(1) != "bash":
                continue
            before = text[:m.start()]
            # the markers: the HTML comments right before the fence
            marks = []
            rest = before.rstrip()
            while rest.endswith("-->"):
                start = rest.rfind("<!--")
                mm = _MARK.fullmatch(rest[start:])
                if mm:
                    marks.insert(0, mm.group(1))
                rest = rest[:start].rstrip()
            b = Block(path, before.count("\n") + 1, commands_of(m.group(2)))
            for mark in marks:
                kind, _, value = mark.partition(":")
                kind, value = kind.strip(), value.strip()
                if kind == "parse-only":
                    b.parse_only = value
                elif kind == "setup":
                    b.setup.append(value)
                elif kind == "file":
                    b.files.append(value.split())
                elif kind == "mirror":
                    b.mirror.append(value.split())
                else:
                    raise ValueError(f"{b.name}: unknown doc-test marker {mark!r}")
            found.append(b)
    return found


def shorten(command: str) -> tuple[str, dict[str, str]]:
    """(command, extra environment) with only the steps and pairs shortened: flags added
    at the end (a later flag wins in click), or the environment variables a script reads."""
    words = shlex.split(command)
    env: dict[str, str] = {}
    if words[0] in ("p2net-train", "torchrun"):
        command += " --steps 1 --val-pairs 1"
    elif words[0] == "p2net-eval":
        command += " --max-queries 2" if "--localize" in words else " --max-pairs 2"
    elif words[:3] == ["bash", "scripts/dev.sh", "demo"]:
        # the chain as written, on 5-frame sequences (one 5-frame fragment each)
        env = {"P2_DEMO_STEPS": "1", "P2_DEMO_EVAL_PAIRS": "2", "P2_DEMO_FRAMES": "5"}
    elif words[:2] == ["bash", "bench/synthetic_recipe.sh"]:
        env = {"SCENES": "2", "FRAMES": "12", "STEPS": "2"}
    return command, env
