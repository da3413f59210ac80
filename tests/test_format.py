"""Format 3 (issue 39): shards written before it still read and verify; quantised labels
keep their stated bounds; the content hash does not depend on the PNG encoder."""

from __future__ import annotations

import gzip
import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from scipy.spatial import cKDTree

from p2data import schema
from p2data.config import MAX_DEPTH_TOLERANCE_M, BuildPairsConfig
from p2data.errors import InputError
from p2data.stages.pairs import build_pairs

DATA = Path(__file__).parent / "data"
V2_SHARD = DATA / "shards/stairs-seq-01-format2.h5.gz"
#: Recorded when the format-2 shard was written (tests/data/README.md).
V2_CONTENT_HASH = "087979c711920f01b20ca42511f5897fb21cabac68be1e43c55782f22ccface6"
V2_FILE_SHA256 = "89de4bec98caf5a8b3cf433f209369f95821ae88625ac11c78eeb20d574b9193"


@pytest.fixture(scope="module")
def v2_shard(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("v2") / "seq-01.h5"
    with gzip.open(V2_SHARD) as src, open(out, "wb") as dst:
        shutil.copyfileobj(src, dst)
    return out


def test_a_format_2_shard_still_reads_verifies_and_keeps_its_content_hash(v2_shard):
    assert schema.file_sha256(v2_shard) == V2_FILE_SHA256
    assert schema.validate(v2_shard) == []
    assert schema.content_hash(v2_shard) == V2_CONTENT_HASH
    r = schema.ShardReader(v2_shard)
    assert r.attrs["format_version"] == 2 and len(r) == 3
    pixel, point, residual = r.labels(0)
    assert pixel.dtype == np.float32 and residual.dtype == np.float32
    np.testing.assert_array_equal(pixel[0], np.float32([66.977516, 20.498823]))
    assert residual[0] == np.float32(-0.003986228)
    assert len(r.depth_residuals()) == 8006 and r.image_origin(0) == -1
    assert r[0].image.shape == (480, 640, 3)


def test_a_format_2_shard_reads_through_the_training_dataset(v2_shard):
    pytest.importorskip("torch")
    from p2net.data.dataset import DataConfig, ShardPairDataset  # noqa: PLC0415 - train extra
    from p2net.model.pyramid import PyramidConfig  # noqa: PLC0415

    pyramid = PyramidConfig(num_levels=2, first_voxel_m=0.05, conv_radius_voxels=2.5,
                            neighbor_limits=(16, 16))
    ds = ShardPairDataset([v2_shard], DataConfig(num_correspondences=32), pyramid)
    item = ds[0]
    assert len(ds) == 3 and item["image"].shape == (3, 480, 640)
    assert len(item["pixel"]) == 32


@pytest.fixture(scope="module")
def new_shards(real_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("v3")
    cfg = BuildPairsConfig(root=real_root, scene="stairs", out_dir=out, split="all",
                           sequences=("seq-01",), frames_per_fragment=3, voxel_size_m=0.05)
    build_pairs(cfg)
    return out


def test_the_same_build_in_format_3_verifies_and_keeps_every_label_within_its_step(
        new_shards, v2_shard):
    """The same command as the format-2 shard's: every label within half a step of the
    format-2 float32 value, poses to 1e-12, image bytes unchanged."""
    shard = new_shards / "stairs/seq-01.h5"
    assert schema.validate(shard) == []
    new, old = schema.ShardReader(shard), schema.ShardReader(v2_shard)
    assert new.attrs["format_version"] == 3 and "seed" not in new.attrs
    s = new.attrs["pixel_units_per_px"]
    assert s == 32.0 and new.attrs["depth_residual_units_per_m"] == 1e4
    assert len(new) == len(old) == 3
    # The format-2 shard was built when poses went through BLAS's matmul and LAPACK's SVD;
    # they are written out now (the same bits on every CPU, issue 53). A pose differs in its
    # last bits, and 7-Scenes' millimetre depths put many samples exactly on a 5 cm voxel
    # face, so some voxels gain or lose a sample: labels are compared point by point where
    # the fragment point is the same (within 10 um), at least 90 % of them.
    for i in range(3):
        (pn, qn, rn), (po, qo, ro) = new.labels(i), old.labels(i)
        dist, j = cKDTree(old[i].points[qo]).query(new[i].points[qn])
        same = dist < 1e-5
        assert same.sum() >= 0.9 * len(qo)
        assert np.abs(pn[same] - po[j[same]]).max() <= 0.5 / s + 1e-4  # + float32 rounding
        assert np.abs(rn[same] - ro[j[same]]).max() <= 0.5e-4 + 1e-7
        np.testing.assert_allclose(new[i].T_world_camera, old[i].T_world_camera, rtol=0,
                                   atol=1e-12)
        assert new.image_origin(i) == 0  # 7-Scenes' own PNG bytes, stored as they are
        np.testing.assert_array_equal(new[i].image, old[i].image)
    with h5py.File(shard) as f, h5py.File(v2_shard) as g:
        for name in ("pairs/image_bytes", "pairs/frame"):
            np.testing.assert_array_equal(f[name][()], g[name][()])
        assert f["corr/pixel_units"].compression == "gzip"
        assert f["corr/pixel_units"].dtype == np.uint16
        assert f["corr/depth_residual_units"].dtype == np.int16


def test_pixel_steps_halve_only_where_an_image_is_too_wide_for_uint16():
    assert schema.pixel_units_per_px((480, 640)) == 32.0
    assert schema.pixel_units_per_px((968, 1296)) == 32.0  # ScanNet's colour
    assert schema.pixel_units_per_px((2048, 1500)) == 32.0
    assert schema.pixel_units_per_px((2049, 100)) == 16.0
    assert schema.pixel_units_per_px((100, 20000)) == 2.0
    rng = np.random.default_rng(0)
    for hw in ((480, 640), (5000, 8000)):
        s = schema.pixel_units_per_px(hw)
        px = rng.uniform(0, np.array(hw[::-1]) - 1, size=(10000, 2))
        back = schema.units_to_pixel(schema.pixel_to_units(px, s), s)
        assert np.abs(back - px).max() <= 0.5 / s + 1e-6
    with pytest.raises(ValueError, match="outside"):
        schema.pixel_to_units(np.array([[-1.0, 0.0]]), 32.0)


def test_residual_steps_hold_every_tolerance_a_build_accepts(real_root, tmp_path):
    assert MAX_DEPTH_TOLERANCE_M <= schema.MAX_DEPTH_RESIDUAL_M
    r = np.linspace(-MAX_DEPTH_TOLERANCE_M, MAX_DEPTH_TOLERANCE_M, 10001)
    u = schema.residual_to_units(r, schema.DEPTH_RESIDUAL_UNITS_PER_M)
    back = schema.units_to_residual(u, schema.DEPTH_RESIDUAL_UNITS_PER_M)
    assert np.abs(back - r).max() <= 0.5e-4 + 1e-7
    with pytest.raises(ValueError, match="beyond"):
        schema.residual_to_units(np.array([3.3]), schema.DEPTH_RESIDUAL_UNITS_PER_M)
    with pytest.raises(InputError, match="depth_tolerance_m must be at most"):
        BuildPairsConfig(root=real_root, scene="stairs", out_dir=tmp_path,
                         depth_tolerance_m=3.5)


def _reencode_images(shard: Path, level: int, flip_pixel: bool = False) -> None:
    """Rewrite every stored image as PNG at another zlib level: other bytes, same pixels
    (what another OpenCV or zlib does to an image p2data encodes); ``flip_pixel`` also
    changes one pixel of the first image."""
    with h5py.File(shard, "r+") as f:
        off = f["pairs/image_offsets"][()]
        blobs = []
        for n in range(len(off) - 1):
            rgb = schema.decode_image(f["pairs/image_bytes"][int(off[n]):int(off[n + 1])], "t")
            if flip_pixel and n == 0:
                rgb[0, 0, 0] ^= 1
            ok, buf = cv2.imencode(".png", rgb[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, level])
            assert ok
            blobs.append(buf.ravel())
        new_off = np.concatenate([[0], np.cumsum([len(b) for b in blobs])]).astype(off.dtype)
        for name, data in (("pairs/image_bytes", np.concatenate(blobs)),
                           ("pairs/image_offsets", new_off)):
            old = f[name]
            kw = {"compression": old.compression, "fletcher32": old.fletcher32,
                  "chunks": True}
            del f[name]
            f.create_dataset(name, data=data, maxshape=(None,), **kw)


@pytest.mark.slow
def test_the_content_hash_does_not_depend_on_the_png_encoder(tmp_path):
    """TUM's colour is undistorted and re-encoded by p2data (image_origin 1): the same
    pixels from another encoder give other file bytes but the same content hash."""
    root = DATA / "real_tum"
    cfg = BuildPairsConfig.from_preset("p2net", dataset="tum", root=root,
                                       scene="rgbd_dataset_freiburg1_xyz", out_dir=tmp_path,
                                       split="all")
    (shard,) = build_pairs(cfg)[:-1]
    with schema.ShardReader(shard) as r:
        assert [r.image_origin(i) for i in range(len(r))] == [1] * len(r)
        images = [r[i].image for i in range(len(r))]
    before_hash, before_file = schema.content_hash(shard), schema.file_sha256(shard)
    other = tmp_path / "other.h5"
    shutil.copy(shard, other)
    _reencode_images(other, level=9)
    with h5py.File(shard) as f, h5py.File(other) as g:
        assert f["pairs/image_bytes"].shape != g["pairs/image_bytes"].shape
    assert schema.file_sha256(other) != before_file
    assert schema.validate(other) == []
    assert schema.content_hash(other) == before_hash
    with schema.ShardReader(other) as ro:
        for i, im in enumerate(images):
            np.testing.assert_array_equal(ro[i].image, im)
    # A changed pixel does change it.
    _reencode_images(other, level=9, flip_pixel=True)
    assert schema.content_hash(other) != before_hash


def test_a_source_files_bytes_still_count_as_bytes(new_shards, tmp_path):
    """7-Scenes' own PNG files (image_origin 0) are the source: re-encoding them is a change
    the content hash reports, as the manifest's input digest does."""
    shard = new_shards / "stairs/seq-01.h5"
    other = tmp_path / "other.h5"
    shutil.copy(shard, other)
    _reencode_images(other, level=9)
    assert schema.content_hash(other) != schema.content_hash(shard)


def test_the_writer_takes_quantised_labels_only_at_its_own_step(tmp_path):
    # A caller that quantised the labels says with which step; the shard's step is derived
    # from its image size in one place (schema.pixel_units_per_px), so a mismatch is refused.
    w = schema.ShardWriter(tmp_path / "s.h5", {}, (480, 640))
    step = schema.pixel_units_per_px((480, 640))
    px = schema.pixel_to_units(np.array([[10.0, 20.0]]), step)
    assert w.pixel_units(px, step) is px
    with pytest.raises(ValueError, match="quantised at"):
        w.pixel_units(px, step / 2)
    res = schema.residual_to_units(np.array([0.001]), schema.DEPTH_RESIDUAL_UNITS_PER_M)
    with pytest.raises(ValueError, match="quantised at"):
        w.residual_units(res, None)
    w.abandon()
