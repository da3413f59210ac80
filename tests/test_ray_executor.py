"""build-pairs --executor ray: the same shards as the local executor (a local Ray on 2 CPUs)."""

from __future__ import annotations

import sys

import pytest

from p2data import schema
from p2data.config import BuildPairsConfig
from p2data.stages.pairs import build_pairs


def _cfg(root, out, **kw) -> BuildPairsConfig:
    return BuildPairsConfig.from_preset("p2net", root=root, scene="synth", out_dir=out,
                                        split="all", frames_per_shard=5, **kw)


@pytest.mark.slow
def test_ray_gives_the_shards_of_the_local_executor(synth_root, tmp_path):
    pytest.importorskip("ray")  # in the test extra, so CI runs this
    local = build_pairs(_cfg(synth_root, tmp_path / "local", workers=1))
    ray_built = build_pairs(_cfg(synth_root, tmp_path / "ray", executor="ray", workers=2))
    assert [p.name for p in ray_built] == [p.name for p in local]
    assert len(local) == 5  # 4 shards and the manifest
    for a, b in zip(local[:-1], ray_built[:-1], strict=True):
        assert schema.content_hash(a) == schema.content_hash(b)
    # Resumable the same way: a re-run keeps every complete shard.
    again = build_pairs(_cfg(synth_root, tmp_path / "ray", executor="ray", workers=2))
    assert [p.stat().st_mtime_ns for p in again[:-1]] == [
        p.stat().st_mtime_ns for p in ray_built[:-1]]


def test_without_ray_the_error_says_how_to_install_it(synth_root, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(ValueError, match=r"pip install 'p2data\[ray\]'"):
        build_pairs(_cfg(synth_root, tmp_path, executor="ray"))
