"""Every fenced command block of README.md and docs/*.md runs as written (steps and pairs
shortened: tests/doc_blocks.py) on a synthetic scene shaped like real 7-Scenes chess: its
name, the 7-Scenes layout, six sequences longer than one shard (105 frames against 100 per
shard: every sequence is two parts) and chess's real split files (train: sequences 1, 2, 4,
6; test: 3, 5). A block that cannot run here is marked parse-only with its reason, and its
commands are checked to parse. A doc that drifts from the code fails here.

A ``p2data build-pairs`` command whose build (every option but its --out and how it runs)
was already made by an earlier block of this test run finds that build's shards in its
--out (hard links) and runs as written: it checks them and keeps them, as a re-run over a
complete build does (tests/test_build_pairs.py proves the kept shards are what a fresh
build writes). Each build is made from scratch once per run."""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.doc_blocks import ROOT, Block, blocks, shorten
from tests.loopback import Mirror, source_archives
from tests.scenes import made_once

BIN = Path(sys.executable).parent
FRAMES, UNIQUE = 105, 8
CHESS_TRAIN, CHESS_TEST = (1, 2, 4, 6), (3, 5)
BLOCKS = blocks()


def make_chess(root: Path) -> Path:
    """``root/data/7scenes/chess``: six sequences of 105 frames in the 7-Scenes layout and
    chess's split files. To keep the suite fast, 8 frames per sequence are rendered and
    repeated (frame i is rendered frame i mod 8: the same views, valid files and poses)."""
    from p2data.config import SynthConfig
    from p2data.synth import synth_scene

    data = root / "data" / "7scenes"
    synth_scene(SynthConfig(out_dir=data, scene="chess", num_sequences=6,
                            frames_per_sequence=UNIQUE, seed=0,
                            num_test_sequences=2, n_clutter=60))
    chess = data / "chess"
    for seq in sorted(chess.glob("seq-*")):
        for i in range(UNIQUE, FRAMES):
            for kind in ("color.png", "depth.png", "pose.txt"):
                src = seq / f"frame-{i % UNIQUE:06d}.{kind}"
                os.link(src, seq / f"frame-{i:06d}.{kind}")
    info = json.loads((chess / "synth.json").read_text())
    info["frames_per_sequence"] = FRAMES
    (chess / "synth.json").write_text(json.dumps(info))
    (chess / "TrainSplit.txt").write_text("".join(f"sequence{k}\r\n" for k in CHESS_TRAIN))
    (chess / "TestSplit.txt").write_text("".join(f"sequence{k}\r\n" for k in CHESS_TEST))
    return chess


@pytest.fixture(scope="session")
def chess_workspace(tmp_path_factory) -> Path:
    return made_once(tmp_path_factory, "chess", make_chess)


def _workspace(base: Path, tmp: Path, with_data: bool = True) -> Path:
    """A fresh folder whose data/7scenes is the shared (read-only) chess scene (an empty
    data/ for a block that downloads)."""
    (tmp / "data").mkdir(parents=True)
    if with_data:
        (tmp / "data" / "7scenes").symlink_to(base / "data" / "7scenes")
    for name in ("scripts", "bench"):  # the repository's scripts, as a checkout has them
        (tmp / name).symlink_to(ROOT / name)
    return tmp


def _env(extra: dict[str, str]) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "P2DATA_7SCENES_ROOT"}
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    env["P2DATA_VENV"] = str(BIN.parent)  # scripts/dev.sh: this environment, set up
    return {**env, **extra}


#: build key -> (the workspace of the block that made it, its --out relative to it)
_BUILDS: dict[tuple, tuple[Path, str]] = {}
#: build-pairs options that say where and how a build runs, not what it makes
_HOW = ("out_dir", "workers", "executor", "ray_address", "verbose", "quiet")


def _build_key(cmd: str, cwd: Path) -> tuple[tuple, str] | None:
    """(what a ``p2data build-pairs`` command builds, its --out), or None for another
    command; the split it builds when none is given is the source's default."""
    words = shlex.split(cmd)
    if words[:2] != ["p2data", "build-pairs"]:
        return None
    from p2data.datasets.registry import open_scene
    from p2data.stages.pairs import default_split
    from p2data_cli.main import default_pairs_out, main, resolve_root

    params = dict(main.commands["build-pairs"].make_context("build-pairs", words[2:]).params)
    out = params.get("out_dir") or default_pairs_out(params.get("preset") or "p2net")
    if params.get("split") is None and len(params.get("scenes") or ()) == 1:
        root = cwd / resolve_root(params.get("root"), params.get("dataset") or "7scenes")
        params["split"] = default_split(open_scene(params.get("dataset") or "7scenes", root,
                                                   params["scenes"][0]))
    return tuple(sorted((k, str(v)) for k, v in params.items() if k not in _HOW)), str(out)


def _reuse_build(cmd: str, cwd: Path) -> None:
    """Link the shards and manifest of an earlier identical build into this --out."""
    key = _build_key(cmd, cwd)
    if key is None or key[0] not in _BUILDS or (cwd / key[1]).exists():
        return
    ws, out = _BUILDS[key[0]]
    shutil.copytree(ws / out, cwd / key[1], copy_function=os.link)


def _remember_build(cmd: str, cwd: Path) -> None:
    key = _build_key(cmd, cwd)
    if key is not None and key[0] not in _BUILDS:
        _BUILDS[key[0]] = (cwd, key[1])


def _run(cmd: str, cwd: Path, env: dict[str, str], what: str, shared: bool = True) -> None:
    """Run ``cmd``; ``shared``: its build reads the shared chess scene, so it may reuse an
    identical earlier build and be reused (a block that downloads its own data may not)."""
    if shared:
        _reuse_build(cmd, cwd)
    r = subprocess.run(["bash", "-c", cmd], cwd=cwd, env=_env(env), capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 0, (f"{what}: `{cmd}` exited {r.returncode}\n"
                               f"{r.stdout[-3000:]}\n{r.stderr[-5000:]}")
    if shared:
        _remember_build(cmd, cwd)


def _make_file(spec: list[str], cwd: Path) -> None:
    """A file the reader of the doc brings: a features file or an hloc pairs file."""
    name, kind, queries, map_shards = spec
    if kind == "features":
        from p2net.eval.oracle import write_oracle_features

        write_oracle_features([str(cwd / q) for q in queries.split(",")],
                              [str(cwd / m) for m in map_shards.split(",")], cwd / name)
    elif kind == "pairs":
        from p2data.schema import resolve_shards
        from p2net.eval.retrieval import image_names

        q = [n for _, n in image_names(resolve_shards([cwd / x for x in queries.split(",")]))]
        db = [n for _, n in image_names(resolve_shards([cwd / x
                                                       for x in map_shards.split(",")]))]
        lines = [f"{a} {b}" for a in q for b in db[::max(1, len(db) // 10)][:10]]
        (cwd / name).write_text("\n".join(lines) + "\n")
    else:
        raise ValueError(f"unknown doc-test file kind {kind!r}")


def _parses(cmd: str, block: Block) -> None:
    """A parse-only command: our commands' flags parse; a script exists and knows its
    flags."""
    words = shlex.split(cmd)
    head = words[0]
    if head in ("p2data", "p2net-train", "p2net-eval"):
        from p2data_cli.main import main
        from p2data_cli.p2net import eval_main, train_main

        if head == "p2data":  # the subcommand and its own flags
            assert words[1] in main.commands, f"{block.name}: p2data has no {words[1]}"
            main.commands[words[1]].make_context(words[1], words[2:])
        else:
            cli = {"p2net-train": train_main, "p2net-eval": eval_main}[head]
            cli.make_context(head, words[1:])
    elif head == "python" and words[1].startswith("bench/"):
        script = ROOT / words[1]
        assert script.is_file(), f"{block.name}: {script} does not exist"
        text = script.read_text()
        for w in words[2:]:
            if w.startswith("--"):
                assert f'"{w.split("=")[0]}"' in text, f"{block.name}: {script} has no {w}"
    elif head == "bash":
        assert (ROOT / words[1]).is_file(), f"{block.name}: {words[1]} does not exist"


def doc_group(block: Block) -> str:
    """The test process group of a block (pytest-xdist's loadgroup): the blocks that build
    chess's train split with the default preset (four of them, one build) run in one
    process, the others in another; the chess scene is made once for both (made_once)."""
    for cmd in [*block.setup, *block.commands]:
        words = shlex.split(cmd)
        if words[:2] == ["p2data", "build-pairs"] and "--preset" not in words and \
                "chess" in words and ("--split" not in words or
                                      words[words.index("--split") + 1] == "train"):
            return "doc-chess-train"
    return "doc-other"


@pytest.mark.parametrize("block", [
    pytest.param(b, marks=(pytest.mark.xdist_group(doc_group(b)),
                           *(() if b.parse_only is not None else (pytest.mark.slow,))))
    for b in BLOCKS], ids=[b.name for b in BLOCKS])
def test_doc_block(block: Block, chess_workspace: Path, tmp_path: Path) -> None:
    assert block.commands, f"{block.name}: an empty command block"
    if block.parse_only is not None:
        assert block.parse_only, f"{block.name}: parse-only needs a reason"
        for cmd in block.commands:
            _parses(cmd, block)
        return
    cwd = _workspace(chess_workspace, tmp_path / "ws", with_data=not block.mirror)
    for cmd in block.setup:
        _run(cmd, cwd, {}, f"{block.name} (setup)")
    for spec in block.files:
        _make_file(spec, cwd)
    with Mirror(_mirror_files(block.mirror, tmp_path / "mirror")) as mirror:
        for cmd in block.commands:
            short, env = shorten(cmd)
            # the demo writes under the workspace, not the checkout
            _run(short, cwd, {**env, "P2_DEMO_OUT": str(cwd / "out/demo"),
                              "P2DATA_MIRROR": mirror.url}, block.name,
                 shared=not block.mirror)


def _mirror_files(specs: list[list[str]], tmp: Path) -> dict[str, bytes]:
    """The archives a doc block's mirror serves: small stand-ins, each packed as its source
    ships it (tests/loopback.py)."""
    files: dict[str, bytes] = {}
    for source, scene in specs:
        files.update(source_archives(source, scene, tmp))
    return files


@pytest.mark.xdist_group("doc-other")
def test_every_doc_block_is_found_and_the_fixture_is_shaped_like_chess(chess_workspace):
    names = {b.path.name for b in BLOCKS}
    assert {"README.md", "p2net.md", "export.md", "scale.md", "sources.md"} <= names
    chess = chess_workspace / "data/7scenes/chess"
    seqs = sorted(p.name for p in chess.glob("seq-*"))
    assert seqs == [f"seq-{k:02d}" for k in range(1, 7)]
    assert len(list((chess / "seq-01").glob("*.color.png"))) == FRAMES > 100
    assert (chess / "TrainSplit.txt").read_text().split() == [
        f"sequence{k}" for k in CHESS_TRAIN]
    assert np.isfinite(np.loadtxt(chess / "seq-06" / f"frame-{FRAMES - 1:06d}.pose.txt")).all()


def test_an_untagged_block_holds_no_command():
    """Command blocks are tagged bash, so that this test finds them."""
    import re

    from tests.doc_blocks import DOCS

    for path in DOCS:
        for m in re.finditer(r"^```(\w*)\n(.*?)^```", path.read_text(), re.S | re.M):
            if m.group(1) == "":
                for line in m.group(2).splitlines():
                    assert not re.match(r"\s*(p2data|p2net-train|p2net-eval|python bench|bash)"
                                        r"\s", line), f"{path.name}: untagged commands: {line}"

