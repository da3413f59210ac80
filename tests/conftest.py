"""Shared fixtures: the real 7-Scenes sample and small synthetic scenes built in code, each
built once per test run (by the first pytest-xdist process that needs it: made_once) and
read-only; and the ``slow`` marker (``bash scripts/dev.sh test -m "not slow"``: the fast
tier)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from p2data.config import BuildPairsConfig, SynthConfig
from p2data.stages.pairs import build_pairs
from p2data.synth import synth_scene
from p2data.synth.layouts import pack_7scenes_zip
from tests.scenes import made_once

DATA = Path(__file__).parent / "data"


def _module_fixtures(item) -> bool:
    """Whether the test uses a fixture built once per module."""
    info = getattr(item, "_fixtureinfo", None)
    return info is not None and any(
        defs and defs[-1].scope == "module" for defs in info.name2fixturedefs.values())


def pytest_collection_modifyitems(config, items) -> None:
    """The doc blocks first, then the other slow tests, each part in file order: with
    several test processes the longest work starts first and the short tests fill in at the end.

    The tests of one module that share a module fixture run together, in one test process
    (their own xdist group, ranked with its earliest test): split between processes or
    between the slow and the fast part, each part built the fixture again (seven builds of
    two synthetic 12-Scenes / ScanNet scenes, 11 s each, in tests/test_sources.py)."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None and _module_fixtures(item):
            item.add_marker(pytest.mark.xdist_group(f"module-{item.module.__name__}"))

    def own_rank(item) -> int:
        group = item.get_closest_marker("xdist_group")
        if group is not None and group.args[0].startswith("doc-"):
            return 0
        return 1 if item.get_closest_marker("slow") is not None else 2

    def group(item) -> str | None:
        mark = item.get_closest_marker("xdist_group")
        return mark.args[0] if mark is not None else None

    first: dict[str, int] = {}
    for item in items:
        g = group(item)
        if g is not None:
            first[g] = min(first.get(g, 2), own_rank(item))
    items.sort(key=lambda item: first[group(item)] if group(item) else own_rank(item))


def pytest_configure(config) -> None:
    config.addinivalue_line("markers", "slow: builds scenes, trains or runs a documented "
                                       "command (left out of the fast tier)")
    # The suite's outputs are scratch: renamed into place whole, not flushed to disk (a
    # flush per exported file cost an export of the doc scene half its time); the test
    # processes and the commands they start inherit it. tests/test_atomic.py sets its own.
    os.environ.setdefault("P2DATA_FSYNC", "0")
    if os.environ.get("PYTEST_XDIST_WORKER"):
        # Several test processes share the cores: one math thread each (two OpenMP threads
        # per process on 2 cores stall each other), in the subprocesses they start too.
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[var] = "1"
        try:
            import torch
        except ImportError:  # p2data alone
            return
        torch.set_num_threads(1)


@pytest.fixture(scope="session")
def real_root() -> Path:
    """Read-only root holding the real ``stairs`` sample (do not modify: copy it)."""
    return DATA / "real_7scenes"


@pytest.fixture()
def real_copy(tmp_path: Path, real_root: Path) -> Path:
    """A writable copy of the real sample, for tests that break files."""
    dst = tmp_path / "real"
    shutil.copytree(real_root, dst)
    return dst


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory) -> Path:
    """A small synthetic scene ``synth``: 2 sequences x 8 frames, seed 0 (read-only)."""
    return made_once(tmp_path_factory, "synth", lambda root: synth_scene(SynthConfig(
        out_dir=root, scene="synth", num_sequences=2, frames_per_sequence=8, seed=0)))


@pytest.fixture(scope="session")
def synth_pairs(synth_root, tmp_path_factory) -> Path:
    """build-pairs (preset p2net, split all) on ``synth_root``: synth/seq-01.h5 (train),
    synth/seq-02.h5 (test), manifest.json (read-only)."""
    from p2data.config import BuildPairsConfig
    from p2data.stages.pairs import build_pairs

    return made_once(tmp_path_factory, "pairs", lambda out: build_pairs(
        BuildPairsConfig.from_preset("p2net", root=synth_root, scene="synth", out_dir=out,
                                     split="all")))


# The 7-Scenes zips as Microsoft ships them (p2data.synth.layouts.pack_7scenes_zip).
make_7scenes_zip = pack_7scenes_zip


#: The synthetic RGB-D Scenes v2 release folder of the fixtures below.
RGBDSCENES = "rgbd-scenes-v2"


@pytest.fixture(scope="session")
def rgbdscenes_root(tmp_path_factory) -> Path:
    """A synthetic RGB-D Scenes v2 release (read-only): two train videos (scene_01,
    scene_02) and one test video (scene_11), 8 frames each."""
    return made_once(tmp_path_factory, "rgbdscenes", lambda root: synth_scene(SynthConfig(
        out_dir=root, scene=RGBDSCENES, num_sequences=3, frames_per_sequence=8, seed=5,
        layout="rgbdscenes")))


@pytest.fixture(scope="session")
def rgbdscenes_pairs(rgbdscenes_root, tmp_path_factory) -> Path:
    """build-pairs (preset p2net, split all) on ``rgbdscenes_root`` (read-only)."""
    return made_once(tmp_path_factory, "rgbd-pairs", lambda out: build_pairs(
        BuildPairsConfig.from_preset("p2net", dataset="rgbdscenes", root=rgbdscenes_root,
                                     scene=RGBDSCENES, out_dir=out, split="all")))
