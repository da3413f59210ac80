"""`p2data inspect`: summary, --verify catching corruption, --render, and the format doc."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from p2data import schema
from p2data.config import BuildPairsConfig
from p2data.stages.pairs import build_pairs
from p2data_cli.main import main

DOCS = Path(__file__).parents[1] / "docs"


@pytest.fixture(scope="module")
def built(synth_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("inspect")
    build_pairs(BuildPairsConfig.from_preset("p2net", root=synth_root, scene="synth",
                                             out_dir=out))
    return out


def copy_build(built: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "b"
    shutil.copytree(built, dst)
    return dst / "synth/seq-01.h5"


def run(*args):
    return CliRunner().invoke(main, ["-q", "inspect", *map(str, args)], catch_exceptions=False)


def test_summary_text_and_json(built):
    shard = built / "synth/seq-01.h5"
    r = run(shard)
    assert r.exit_code == 0, r.output
    assert "synth / seq-01 (train)" in r.output and "p2data.shard v3.0" in r.output
    assert "R_I = 12.0 px, R_P = 0.015 m" in r.output
    assert "free_space_near_m=0.8" in r.output  # which label rules made the shard
    d = json.loads(run(shard, "--json").output)
    assert d["pairs"] == 8 and d["fragments"] == 2 and d["correspondences"] > 10000
    assert d["correspondences_per_pair"]["min"] >= 128
    assert 0 < d["overlap"]["min"] <= d["overlap"]["median"] <= d["overlap"]["max"] <= 1


def test_verify_passes_on_a_clean_shard(built):
    r = run(built / "synth/seq-01.h5", "--verify")
    assert r.exit_code == 0 and "verify      OK" in r.output


def test_verify_catches_a_flipped_byte_in_a_dataset(built, tmp_path):
    shard = copy_build(built, tmp_path)
    with h5py.File(shard) as f:
        offset = f["corr/pixel_units"].id.get_chunk_info(0).byte_offset
    data = bytearray(shard.read_bytes())
    data[offset + 100] ^= 0xFF
    shard.write_bytes(bytes(data))
    r = run(shard, "--verify", "--json")
    assert r.exit_code == 2  # the problems on stdout, one error line naming the shard
    problems = json.loads(r.output.split("\nerror:")[0])["problems"]
    assert any("corr/pixel_units" in p and "corrupt" in p for p in problems)
    assert any("sha256" in p for p in problems)


def test_verify_without_manifest_still_catches_corruption(built, tmp_path):
    shard = tmp_path / "alone.h5"
    shutil.copy(built / "synth/seq-01.h5", shard)
    with h5py.File(shard) as f:
        offset = f["pairs/image_bytes"].id.get_chunk_info(3).byte_offset
        depth_offset = f["pairs/depth_units"].id.get_chunk_info(2).byte_offset
    data = bytearray(shard.read_bytes())
    data[offset + 50] ^= 0x01
    shard.write_bytes(bytes(data))
    assert any("pairs/image_bytes" in p for p in schema.validate(shard))
    shutil.copy(built / "synth/seq-01.h5", shard)
    data = bytearray(shard.read_bytes())
    data[depth_offset + 50] ^= 0x01
    shard.write_bytes(bytes(data))
    assert any("pairs/depth_units" in p for p in schema.validate(shard))


def test_verify_catches_bad_indices_and_poses(built, tmp_path):
    shard = copy_build(built, tmp_path)
    with h5py.File(shard, "r+") as f:
        f["corr/point"][0] = 10_000_000
        T = f["pairs/T_world_camera"][2]
        T[:3, :3] *= 2
        f["pairs/T_world_camera"][2] = T
        f["fragments/offsets"][1] = f["fragments/offsets"][2] + 1
    problems = schema.validate(shard)
    assert any("offsets" in p for p in problems)
    with h5py.File(shard, "r+") as f:
        f["fragments/offsets"][1] = f["fragments/offsets"][2] - 1000
    problems = schema.validate(shard)
    assert any("corr/point" in p for p in problems)
    assert any("pairs/T_world_camera: rows [2]" in p for p in problems)


def test_other_format_version_is_refused(built, tmp_path):
    shard = copy_build(built, tmp_path)
    with h5py.File(shard, "r+") as f:
        f.attrs["format_version"] = 99
    r = CliRunner().invoke(main, ["inspect", str(shard)])
    assert r.exit_code == 2 and "format_version 99" in r.output
    with pytest.raises(schema.FormatVersionError, match="rebuild"):
        len(schema.ShardReader(shard))


def test_render_draws_labels_and_fragment(built, tmp_path):
    out = tmp_path / "pair.png"
    r = run(built / "synth/seq-01.h5", "--render", 2, "--png", out)
    assert r.exit_code == 0, r.output
    img = cv2.imread(str(out))
    assert img.shape == (480, 640 * 2 + 8, 3)
    right = img[40:, 648:]
    assert (np.abs(right.astype(int) - 40).sum(axis=2) > 0).mean() > 0.3  # points drawn
    r = run(built / "synth/seq-01.h5", "--render", 99, "--png", out)
    assert r.exit_code == 2 and "out of range" in r.output


def test_format_doc_lists_every_field_and_attribute():
    text = (DOCS / "format.md").read_text()
    documented = set(re.findall(r"`/?([a-z_]+(?:/[a-z_A-Z]+)?)`", text))
    for f in schema.FIELDS:
        assert f.name in documented, f"docs/format.md does not document /{f.name}"
        row = next(line for line in text.splitlines() if f"`/{f.name}`" in line)
        assert f.dtype in row, f"docs/format.md gives no dtype {f.dtype} for /{f.name}"
    for a in schema.ATTRS:
        assert a.name in documented, f"docs/format.md does not document attribute {a.name}"


def test_format_doc_h5py_example_runs(built):
    text = (DOCS / "format.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    ns: dict = {}
    exec(code.replace("out/pairs/chess/seq-01.h5", str(built / "synth/seq-01.h5")), ns)
    assert np.abs(ns["uv"] - ns["pix"]).max() < 1 / 64 + 1e-3  # 1/32 px steps (format 3)
