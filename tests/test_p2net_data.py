"""The shard Dataset: determinism per seed, 2 workers, crops, shard resolution, versions."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from p2data.geometry.camera import project_points
from p2data.geometry.transforms import invert_rigid, transform_points
from p2data.schema import FormatVersionError, resolve_shards
from p2net.data.augment import MEAN_RGB, STD_RGB, photometric_jitter
from p2net.data.collate import collate
from p2net.data.dataset import DataConfig, ShardPairDataset
from p2net.data.sampling import EpochSampler, sample_spaced
from p2net.model.p2net import ModelConfig, P2Net
from p2net.train.config import TrainConfig


def reprojection_error(item) -> float:
    cam = transform_points(invert_rigid(item["T_world_camera"]) @ item["T_world_fragment"],
                           item["points"][item["point_index"]].astype(np.float64))
    uv, _ = project_points(cam, item["K"])
    return float(np.abs(uv - item["pixel"]).max())


EXACT = DataConfig(jitter_m=0.0)  # no jitter: labels reproject within their stored step
#: Format 3 stores pixels in 1/32 px steps: a label is at most 1/64 px from its projection.
LABEL_PX = 1 / 64 + 1e-3


def test_items_shapes_and_labels_reproject(synth_pairs):
    ds = ShardPairDataset([synth_pairs / "synth/seq-01.h5"], EXACT)
    assert len(ds) == 8
    it = ds[3]
    assert it["image"].shape == (3, 480, 640) and it["image"].dtype == np.float32
    assert it["pixel"].shape == (128, 2) and it["point_index"].shape == (128,)
    assert len(np.unique(it["point_index"])) == 128  # without replacement
    assert it["safe_radius_px"] == 12.0 and it["safe_radius_m"] == 0.015
    assert reprojection_error(it) < LABEL_PX
    assert len(it["pyramid"]["points"]) == 5


def test_deterministic_per_seed_epoch_and_index(synth_pairs):
    a = ShardPairDataset([synth_pairs / "synth/seq-01.h5"], DataConfig(seed=1, crop_px=128))
    b = ShardPairDataset([synth_pairs / "synth/seq-01.h5"], DataConfig(seed=1, crop_px=128))
    c = ShardPairDataset([synth_pairs / "synth/seq-01.h5"], DataConfig(seed=2, crop_px=128))
    np.testing.assert_array_equal(a[2]["pixel"], b[2]["pixel"])
    np.testing.assert_array_equal(a[2]["image"], b[2]["image"])
    assert not np.array_equal(a[2]["pixel"], c[2]["pixel"])
    b.set_epoch(1)
    assert not np.array_equal(a[2]["pixel"], b[2]["pixel"])


def test_crop_keeps_inside_labels_and_view_points(synth_pairs):
    whole = ShardPairDataset([synth_pairs / "synth/seq-01.h5"],
                             DataConfig(crop_px=96, seed=3, jitter_m=0.0))
    cut = ShardPairDataset([synth_pairs / "synth/seq-01.h5"],
                           DataConfig(crop_px=96, seed=3, jitter_m=0.0, crop_points=True))
    for i in range(4):
        it, ic = whole[i], cut[i]
        assert it["image"].shape == (3, 96, 96) and it["depth"].shape == (96, 96)
        assert it["pixel"].min() >= 0 and it["pixel"].max() <= 95
        assert reprojection_error(it) < LABEL_PX and reprojection_error(ic) < LABEL_PX
        # By default KPConv sees the whole fragment, as in evaluation; crop_points cuts it
        # to the crop's view frustum.
        frag = whole.readers[0][i].points
        assert len(it["points"]) == len(frag) and len(ic["points"]) < len(frag) / 2


def test_sampled_correspondences_are_spaced_by_the_safe_radii(synth_pairs):
    ds = ShardPairDataset([synth_pairs / "synth/seq-01.h5"], EXACT)
    uniform = ShardPairDataset([synth_pairs / "synth/seq-01.h5"],
                               DataConfig(jitter_m=0.0, spacing=0.0))
    half = ShardPairDataset([synth_pairs / "synth/seq-01.h5"],
                            DataConfig(jitter_m=0.0, resize=0.5))
    for i in range(3):
        it = ds[i]
        d2 = np.linalg.norm(it["pixel"][:, None] - it["pixel"][None], axis=2)
        p3 = it["points"][it["point_index"]]
        d3 = np.linalg.norm(p3[:, None] - p3[None], axis=2)
        off = ~np.eye(len(d2), dtype=bool)
        assert d2[off].min() > it["safe_radius_px"] and d3[off].min() > it["safe_radius_m"]
        u = uniform[i]
        du = np.linalg.norm(u["pixel"][:, None] - u["pixel"][None], axis=2)
        assert du[off].min() < u["safe_radius_px"]  # negative control: uniform crowds
        h = half[i]
        assert h["image"].shape == (3, 240, 320) and h["safe_radius_px"] == 6.0
        assert reprojection_error(h) < LABEL_PX
        dh = np.linalg.norm(h["pixel"][:, None] - h["pixel"][None], axis=2)
        assert dh[off].min() > 6.0


def test_sample_spaced_small_cases():
    rng = np.random.default_rng(0)
    pix = np.array([[0.0, 0], [1, 0], [50, 0], [100, 0]])
    xyz = np.array([[0.0, 0, 1], [0, 0, 1.001], [1, 0, 1], [0.0, 0, 1.005]])
    # 0 and 1 are 1 px apart, 3 is 4-5 mm from both in 3D; 2 is far from everything. So
    # the spaced sets are {2} plus exactly one of 0, 1, 3; repeats fill up to 8.
    for seed in range(20):
        pick = sample_spaced(pix, xyz, 8, 12.0, 0.015, np.random.default_rng(seed))
        assert pick.shape == (8,)
        chosen = set(pick.tolist())
        assert 2 in chosen and len(chosen) == 2, chosen
    with pytest.raises(ValueError, match="no candidates"):
        sample_spaced(pix[:0], xyz[:0], 8, 12.0, 0.015, rng)


def test_jitter_is_zero_mean_noise(synth_pairs):
    a = ShardPairDataset([synth_pairs / "synth/seq-01.h5"], EXACT)[0]["points"]
    b = ShardPairDataset([synth_pairs / "synth/seq-01.h5"],
                         DataConfig(jitter_m=0.005))[0]["points"]
    d = b - a
    assert abs(d.mean()) < 2e-4 and 0.004 < d.std() < 0.006


def test_photometric_augmentation_changes_only_the_image(synth_pairs):
    shard = [synth_pairs / "synth/seq-01.h5"]
    plain = ShardPairDataset(shard, EXACT)[2]
    aug = ShardPairDataset(shard, DataConfig(jitter_m=0.0, photometric=0.4))
    a, b = aug[2], aug[2]
    np.testing.assert_array_equal(a["image"], b["image"])  # seeded per (seed, epoch, index)
    for k in ("pixel", "point_index", "points", "depth", "K"):
        np.testing.assert_array_equal(a[k], plain[k])  # labels and geometry untouched
    assert reprojection_error(a) < LABEL_PX
    diff = np.abs(a["image"] - plain["image"]).mean()
    assert diff > 0.05, diff  # normalised units: the image did change
    # Still an image in [0, 1] before normalisation, and blurred or not, its layout intact.
    raw = a["image"].transpose(1, 2, 0) * STD_RGB + MEAN_RGB
    assert raw.min() > -1e-5 and raw.max() < 1 + 1e-5 and raw.shape == (480, 640, 3)
    aug.set_epoch(1)
    assert not np.array_equal(aug[2]["image"], a["image"])
    # Validation items never get it.
    cfg = TrainConfig.from_preset(None, shards=("x",), out_dir="y", **{"data.photometric": 0.4})
    assert cfg.data_config(train=True).photometric == 0.4
    assert cfg.data_config(train=False).photometric == 0.0
    with pytest.raises(ValueError, match="photometric"):
        DataConfig(photometric=1.0)


def test_photometric_jitter_by_hand():
    img = np.full((8, 8, 3), 0.5, np.float32)
    img[:, :4, 0] = 0.8
    rng = np.random.default_rng(0)
    out = photometric_jitter(img, 0.3, rng)
    rng = np.random.default_rng(0)
    b, c, s = rng.uniform(0.7, 1.3, size=3)
    sigma = rng.uniform(0, 0.6)
    x = img * b
    x = (x - x.mean()) * c + x.mean()
    g = x @ np.array([0.299, 0.587, 0.114])
    x = (x - g[..., None]) * s + g[..., None]
    if sigma > 0.05:
        import cv2
        x = cv2.GaussianBlur(x.astype(np.float32), (0, 0), sigmaX=float(sigma))
    np.testing.assert_allclose(out, np.clip(x, 0, 1), atol=1e-5)


@pytest.mark.slow
def test_two_workers_give_the_same_batches(synth_pairs):
    ds = ShardPairDataset([synth_pairs / "synth"], DataConfig(crop_px=96))
    def batches(workers):
        dl = DataLoader(ds, batch_size=2, sampler=EpochSampler(len(ds), 0), collate_fn=collate,
                        num_workers=workers)
        return [(b["index"], b["pixel"], b["points"][0], b["neighbors"][2]) for b in dl]
    one, two = batches(0), batches(2)
    assert len(one) == 8
    for x, y in zip(one, two, strict=True):
        for p, q in zip(x, y, strict=True):
            torch.testing.assert_close(p, q)


def test_collate_offsets_and_shadows(synth_pairs):
    ds = ShardPairDataset([synth_pairs / "synth/seq-01.h5"], DataConfig(crop_px=96))
    a, b = ds[0], ds[1]
    batch = collate([a, b])
    n0a, n0 = len(a["points"]), len(a["points"]) + len(b["points"])
    assert batch["points"][0].shape == (n0, 3)
    assert int(batch["neighbors"][0].max()) == n0  # shadow of the stacked level
    np.testing.assert_array_equal(batch["point_index"][1].numpy(), b["point_index"] + n0a)
    nb_b = batch["neighbors"][0][n0a:].numpy()
    own = b["pyramid"]["neighbors"][0]
    np.testing.assert_array_equal(nb_b[own < len(b["points"])], own[own < len(b["points"])]
                                  + n0a)


def test_resolve_shards_forms(synth_pairs):
    files = sorted((synth_pairs / "synth").glob("*.h5"))
    assert resolve_shards([synth_pairs / "synth"]) == files
    assert resolve_shards([str(synth_pairs / "synth" / "*.h5")]) == files
    assert [p.name for p in resolve_shards([synth_pairs / "manifest.json"])] == [
        f.name for f in files]
    assert resolve_shards([files[0], files[0]]) == [files[0]]
    with pytest.raises(FileNotFoundError, match="no shards there"):
        resolve_shards([synth_pairs / "nope*.h5"])


def test_other_format_version_is_refused(synth_pairs, tmp_path):
    p = tmp_path / "x.h5"
    shutil.copy(synth_pairs / "synth/seq-01.h5", p)
    with h5py.File(p, "r+") as f:
        f.attrs["format_version"] = 99
    with pytest.raises(FormatVersionError, match="format_version 99.*rebuild"):
        ShardPairDataset([p])


def test_voxel_size_mismatch_is_refused(synth_pairs, tmp_path):
    """A shard built with --voxel-size 0.01 must not train silently on a 1.5 cm pyramid."""
    p = tmp_path / "fine.h5"
    shutil.copy(synth_pairs / "synth/seq-01.h5", p)
    with h5py.File(p, "r+") as f:
        cfg = json.loads(f.attrs["config"])
        cfg["voxel_size_m"] = 0.01
        f.attrs["config"] = json.dumps(cfg)
    with pytest.raises(ValueError, match=r"fine\.h5: fragments were built with voxel_size_m "
                                         r"= 0\.01 m but .*first_voxel_m\) is 0\.015 m"):
        ShardPairDataset([p])
    # A network whose pyramid starts at 1 cm takes it.
    assert len(ShardPairDataset([p], pyramid=ModelConfig(first_voxel_m=0.01).pyramid())) == 8


def test_rgb_point_features(synth_pairs):
    ds = ShardPairDataset([synth_pairs / "synth/seq-01.h5"],
                          DataConfig(crop_px=64, point_features="ones+rgb"))
    it = ds[0]
    f = it["features"]
    assert f.shape == (len(it["points"]), 4) and np.all(f[:, 0] == 1)
    assert 0 <= f[:, 1:].min() and f[:, 1:].max() <= 1 and f[:, 1:].std() > 0.01
    net = P2Net(ModelConfig(point_width=16, pixel_channels=(8,) * 8 + (32,), descriptor_dim=32,
                            point_in_channels=4))
    out = net(collate([it]))
    assert out.desc_3d.shape == (len(it["points"]), 32)
    with pytest.raises(ValueError, match="point_features"):
        DataConfig(point_features="xyz")


def test_weighted_order_draws_sources_by_weight_and_cycles_each_source():
    from p2net.data.sampling import weighted_order

    sources = np.array(["tum"] * 90 + ["synthetic"] * 10, dtype=object)
    rng = np.random.default_rng(0)
    counts = {"tum": 0, "synthetic": 0}
    for _ in range(50):
        order = weighted_order(sources, {"tum": 1.0, "synthetic": 1.0}, rng)
        assert len(order) == 100
        for s in counts:
            counts[s] += int((sources[order] == s).sum())
        syn = order[sources[order] == "synthetic"]
        # A small source is cycled: every item before any repeats.
        first = syn[:10]
        assert len(set(first.tolist())) == min(10, len(syn))
        tum = order[sources[order] == "tum"]
        assert len(set(tum.tolist())) == len(tum)  # a large one is subsampled, no repeats
    assert abs(counts["synthetic"] / 5000 - 0.5) < 0.03
    np.testing.assert_array_equal(weighted_order(sources, {"tum": 3}, np.random.default_rng(1)),
                                  weighted_order(sources, {"tum": 3}, np.random.default_rng(1)))
    only = weighted_order(sources, {"tum": 0.0, "synthetic": 1.0}, np.random.default_rng(2))
    assert set(sources[only]) == {"synthetic"}
    with pytest.raises(ValueError, match="positive sum"):
        weighted_order(sources, {"tum": 0.0, "synthetic": 0.0}, np.random.default_rng(2))


@pytest.mark.slow
def test_training_on_two_sources_reports_each(synth_pairs, tmp_path):
    """Shards of two sources (the synthetic scene and the real TUM sample): each step names
    its source; the weights set how often each comes; validation reports a loss per
    source."""
    from pathlib import Path

    from p2data.config import BuildPairsConfig
    from p2data.stages.pairs import build_pairs
    from p2net.train import train
    from p2net.train.config import TrainConfig
    from p2net.train.run_dir import read_metrics

    tum = build_pairs(BuildPairsConfig.from_preset(
        "p2net", dataset="tum", root=Path(__file__).parent / "data/real_tum",
        scene="rgbd_dataset_freiburg1_xyz", out_dir=tmp_path / "tum",
        frames_per_fragment=2, frames_per_shard=2))[:-1]
    syn = synth_pairs / "synth/seq-01.h5"
    cfg = TrainConfig.from_preset(
        None, shards=(str(syn), str(tum[0])),
        val_shards=(str(tum[-1]), str(synth_pairs / "synth/seq-02.h5")),
        allow_test_shards=True,  # the fixture's seq-02 is its test sequence
        out_dir=tmp_path / "run", steps=12, epochs=100, source_weights={"tum": 3.0,
                                                                        "synthetic": 1.0},
        **{"data.crop_px": 64, "data.crop_points": True, "model.point_width": 8,
           "model.pixel_channels": (8, 8, 8, 8, 16, 16, 16, 16, 32)})
    assert cfg.source_weights == (("tum", 3.0), ("synthetic", 1.0))
    train(cfg)
    rows = [r for r in read_metrics(tmp_path / "run") if "loss" in r]
    seen = [r["source"] for r in rows]
    assert set(seen) == {"tum", "synthetic"} and seen.count("tum") > seen.count("synthetic")
    val = [r for r in read_metrics(tmp_path / "run") if "val_loss" in r]
    assert val and {"val_loss_tum", "val_loss_synthetic"} <= set(val[-1])
    with pytest.raises(ValueError, match="source weights"):
        TrainConfig.from_preset(None, shards=("x",), out_dir=tmp_path,
                                source_weights={"tum": -1.0})
