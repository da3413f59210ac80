"""Bad shard inputs: every way of passing something that is not a shard gets an error that
names the file, says what it is and what to do (one gateway: p2data.schema.open_shard)."""

from __future__ import annotations

import shutil

import pytest
from click.testing import CliRunner

from p2data import schema
from p2data_cli.main import main
from p2data_cli.p2net import eval_main, train_main


def _invoke(cmd, args):
    return CliRunner().invoke(cmd, [str(a) for a in args])


def test_truncated_shard(synth_pairs, tmp_path):
    bad = tmp_path / "seq-01.h5"
    data = (synth_pairs / "synth/seq-01.h5").read_bytes()
    bad.write_bytes(data[:500_000])
    r = _invoke(main, ["inspect", bad, "--verify"])
    assert r.exit_code == 2
    assert f"{bad}: is truncated (500,000 of {len(data):,} bytes)" in r.output
    assert "--overwrite" in r.output
    (problem,) = schema.validate(bad)
    assert "is truncated" in problem
    with pytest.raises(schema.NotAShard, match="is truncated"):
        len(schema.ShardReader(bad))


def test_text_file_as_shards(tmp_path):
    txt = tmp_path / "shards.txt"
    txt.write_text("out/pairs/chess/seq-01.h5\n")
    r = _invoke(train_main, ["--shards", txt, "--out", tmp_path / "run", "--steps", "1"])
    assert r.exit_code == 2, r.output
    assert f"{txt}: is a text file, not a shard" in r.output and "build-pairs" in r.output


def test_manifest_where_a_shard_is_expected(synth_pairs, tmp_path):
    manifest = synth_pairs / "manifest.json"
    r = _invoke(main, ["inspect", manifest])
    assert r.exit_code == 2
    assert f"{manifest}: is a build manifest, not a shard" in r.output
    empty = tmp_path / "empty.h5"
    empty.write_bytes(b"")
    r = _invoke(main, ["inspect", empty])
    assert r.exit_code == 2 and "is empty, not a shard" in r.output


def test_other_format_version_and_folders(synth_pairs, tmp_path):
    import h5py

    shard = tmp_path / "v9.h5"
    shutil.copy(synth_pairs / "synth/seq-01.h5", shard)
    with h5py.File(shard, "r+") as f:
        f.attrs["format_version"] = 9
    r = _invoke(eval_main, ["--shards", shard, "--checkpoint", shard])
    assert r.exit_code != 0
    with pytest.raises(schema.FormatVersionError, match=r"format_version 9, this p2data reads "
                                                        r"versions 1, 2, 3; rebuild"):
        schema.open_shard(shard)
    with pytest.raises(schema.NotAShard, match="is a folder, not a shard"):
        schema.open_shard(tmp_path)
    with pytest.raises(FileNotFoundError, match="no such shard"):
        schema.open_shard(tmp_path / "missing.h5")


def test_a_manifest_copied_away_from_its_shards_names_itself(synth_pairs, tmp_path):
    from p2data.schema import resolve_shards

    away = tmp_path / "s" / "manifest.json"
    away.parent.mkdir()
    away.write_text((synth_pairs / "manifest.json").read_text())
    with pytest.raises(FileNotFoundError) as e:
        resolve_shards([away])
    msg = str(e.value)
    assert str(away) in msg and "synth/seq-01.h5" in msg and str(away.parent) in msg
    assert "keep manifest.json beside" in msg
    (tmp_path / "not.json").write_text('{"format": "something"}')
    with pytest.raises(ValueError, match="is not a build manifest"):
        resolve_shards([tmp_path / "not.json"])
