"""Synthetic rooms with variety (p2data.synth.variety, `p2data synth --variety --scenes N`): one
seed, one scene, every choice recorded; labels exact where the depth is; the sensor model's
parts do what they say."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from p2data import schema
from p2data.config import BuildPairsConfig, SynthConfig
from p2data.errors import InputError
from p2data.stages.pairs import build_pairs
from p2data.synth import synth_scene
from p2data.synth.variety import SensorParams, TextureParams, build_room, draw_params
from p2data.synth.variety_render import _motion_kernel, exposure_walk, sensor_depth, texture_value
from p2data_cli.main import main
from tests.label_truth import judge_shard


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


@pytest.mark.slow
def test_two_seeds_differ_and_one_seed_gives_the_same_bytes(tmp_path):
    args = ["-q", "synth", "--scene", "room", "--num-scenes", "2", "--variety", "--layout",
            "folder", "--num-sequences", "1", "--frames-per-sequence", "3", "--seed", "7"]
    for d in ("a", "b"):
        r = CliRunner().invoke(main, [*args, "--out", str(tmp_path / d),
                                      "--workers", "2" if d == "a" else "1"])
        assert r.exit_code == 0, r.output
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert a == b  # the same seeds: the same bytes, for 2 workers or 1
    assert sorted({k.split("/")[0] for k in a}) == ["room-0007", "room-0008"]
    p7 = json.loads(a["room-0007/synth.json"])["params"]
    p8 = json.loads(a["room-0008/synth.json"])["params"]
    assert p7["room"]["size_m"] != p8["room"]["size_m"]
    assert p7["sensor"]["K_color"] != p8["sensor"]["K_color"]
    assert a["room-0007/seq-01/frame-000000.color.png"] != \
        a["room-0008/seq-01/frame-000000.color.png"]


def test_every_choice_is_recorded_and_the_folder_reader_reads_the_cameras(tmp_path):
    synth_scene(SynthConfig(out_dir=tmp_path, scene="room", variety=True, layout="folder",
                            num_sequences=1, frames_per_sequence=2, seed=3))
    info = json.loads((tmp_path / "room/synth.json").read_text())
    p = info["params"]
    assert set(p) == {"seed", "room", "light", "sensor", "step_m", "textures"}
    assert {"size_m", "notch_m", "n_objects", "n_furniture", "n_clutter"} <= set(p["room"])
    assert {"noise_sigma_at_1m_m", "disparity_k", "shadow_px", "dark_dropout",
            "shiny_dropout", "exposure", "motion_blur", "K_color", "T_color_depth"} <= \
        set(p["sensor"])
    assert {t["family"] for t in p["textures"]} <= {"waves", "checker", "stripes", "fbm",
                                                     "wood", "marble", "tiles", "dots",
                                                     "plain"}
    assert len({t["family"] for t in p["textures"]}) >= 5
    assert info["calibration"]["K_color"] == p["sensor"]["K_color"]
    from p2data.datasets.registry import open_scene

    s = open_scene("folder", tmp_path, "room")
    np.testing.assert_allclose(s.K_color, p["sensor"]["K_color"])
    np.testing.assert_allclose(s.T_color_depth, p["sensor"]["T_color_depth"])
    assert not s.known_scene()  # its shards say folder-layout: a synthetic look-alike
    with pytest.raises(InputError, match="--variety writes the layouts folder, 7scenes"):
        SynthConfig(out_dir=tmp_path, variety=True, layout="scannet")


@pytest.mark.slow
def test_labels_meet_the_bar_on_a_varied_scene(tmp_path):
    # Exact depth (the holes, cameras, lights, exposure and blur of the scene stay): the
    # bar of the label checks, 99.9 % within 1 cm of the true surface, <= 0.1 % occluded.
    synth_scene(SynthConfig(out_dir=tmp_path / "raw", scene="room", variety=True,
                            layout="folder", num_sequences=1, frames_per_sequence=10, seed=5,
                            exact_depth=True))
    (shard,) = build_pairs(BuildPairsConfig.from_preset(
        "p2net", dataset="folder", root=tmp_path / "raw", scene="room",
        out_dir=tmp_path / "pairs"))[:-1]
    assert schema.ShardReader(shard).attrs["dataset"] == "folder-layout"
    j = judge_shard(shard, tmp_path / "raw/room")
    assert len(j["dist_m"]) > 100_000
    assert (j["dist_m"] < 0.01).mean() >= 0.999 and j["occluded"].mean() <= 0.001
    assert np.median(j["reproj_px"]) < 0.05


def _sensor(**kw) -> SensorParams:
    K = [[580.0, 0, 31.5], [0, 580.0, 23.5], [0, 0, 1]]
    base = dict(K_depth=K, K_color=K, T_color_depth=np.eye(4).tolist(), depth_hw=(48, 64),
                color_hw=(48, 64), noise_sigma_at_1m_m=0.0, disparity_k=0.0, shadow_px=0,
                dark_dropout=0.0, shiny_dropout=0.0, speckles=0)
    return SensorParams(**(base | kw))


class _Room:
    """The smallest stand-in of a VariedRoom for sensor_depth: materials per triangle."""

    def __init__(self, sensor: SensorParams, dark: bool = False) -> None:
        rgb = (0.05, 0.05, 0.05) if dark else (0.6, 0.6, 0.6)
        tex = TextureParams("plain", rgb, rgb, 0.1, 0.5, (1.0, 0.0, 0.0), 0, False)
        self.params = type("P", (), {"sensor": sensor, "textures": (tex,)})()
        self.triangle_material = np.zeros(1, np.int64)


def test_sensor_noise_grows_with_z_squared_and_quantises_disparity():
    z = np.concatenate([np.full((24, 64), 1.0), np.full((24, 64), 3.0)]).astype(np.float32)
    ones, tri = np.ones_like(z), np.zeros(z.shape, np.int64)
    rng = np.random.default_rng(0)
    d = sensor_depth(_Room(_sensor(noise_sigma_at_1m_m=0.002)), z, ones, tri, rng)
    s1, s3 = d[:24].astype(float).std(), d[24:].astype(float).std()
    assert abs(s1 - 2.0) < 0.4 and abs(s3 / s1 - 9.0) < 1.5  # mm: 2 at 1 m, 18 at 3 m
    q = sensor_depth(_Room(_sensor(disparity_k=350.0)), z + 0.004, ones, tri, rng)
    levels = np.unique(q[24:])
    assert len(levels) == 1 and abs(int(levels[0]) - 1000 * 350 / round(350 / 3.004)) <= 1


def test_shadow_dark_surfaces_and_range_make_holes():
    z = np.full((48, 64), 2.0, np.float32)
    z[:, 20:30] = 1.0  # a nearer post: its shadow falls right of it
    ones, tri = np.ones_like(z), np.zeros(z.shape, np.int64)
    rng = np.random.default_rng(1)
    d = sensor_depth(_Room(_sensor(shadow_px=3)), z, ones, tri, rng)
    assert (d[:, 30:33] == 0).all() and (d[:, 33:] > 0).all() and (d[:, 17:20] > 0).all()
    dark = sensor_depth(_Room(_sensor(dark_dropout=0.5), dark=True), z, ones, tri, rng)
    assert 0.4 < (dark == 0).mean() < 0.6
    far = sensor_depth(_Room(_sensor()), np.full((48, 64), 5.0, np.float32), ones, tri, rng)
    assert (far == 65535).all()
    graze = sensor_depth(_Room(_sensor()), z, np.full_like(z, 0.05), tri, rng)
    assert (graze == 0).all()


def test_exposure_textures_and_blur_kernel():
    p = draw_params(4)
    g = exposure_walk(p, np.random.default_rng(0), 200)
    lo, hi = p.sensor.exposure
    assert (g >= lo - 1e-9).all() and (g <= hi + 1e-9).all() and g.std() > 0
    pts = np.random.default_rng(0).uniform(0, 3, size=(2000, 3))
    room = build_room(p)
    for tex in room.params.textures[:20]:
        v = texture_value(tex, pts)
        assert v.shape == (2000,) and (v >= 0).all() and (v <= 1).all()
        np.testing.assert_array_equal(v, texture_value(tex, pts))  # a function of the point
    k = _motion_kernel(np.array([6.0, 0.0]))
    assert abs(k.sum() - 1) < 1e-6 and k.shape == (7, 7) and (k[3] > 0).sum() == 7
    assert _motion_kernel(np.array([0.3, 0.2])) is None


def test_photo_textures_are_photographs_with_their_licences(tmp_path):
    from p2data.synth.photos import PHOTOS, photo_albedo

    args = ["-q", "synth", "--scene", "room", "--variety", "--photo-textures", "--layout",
            "folder", "--num-sequences", "1", "--frames-per-sequence", "2", "--seed", "1003",
            "--out", str(tmp_path / "p")]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    info = json.loads((tmp_path / "p/room/synth.json").read_text())
    used = {t["image"] for t in info["params"]["textures"] if t["family"] == "photo"}
    assert used and set(info["params"]["photo_licences"]) == used
    for name in used:  # every licence is CC0 or public domain, as scikit-image states
        lic = info["params"]["photo_licences"][name]
        assert lic == PHOTOS[name][1] and ("CC0" in lic or "public domain" in lic)
    # without the flag the same seed draws no photo and records nothing about them
    plain = build_room(draw_params(1003))
    assert all(t.family != "photo" for t in plain.params.textures)
    assert "photo_licences" not in plain.params.to_dict()
    assert "image" not in plain.params.to_dict()["textures"][0]
    # the albedo is the photo's pixels: a wall at x = 0 shows the photo's (y, z) plane
    from p2data.synth.photos import load_photo

    img = load_photo("coffee")
    h, w = img.shape[:2]
    scale = 1.0
    rows, cols = np.array([10, 200, 350]), np.array([20, 300, 590])
    pts = np.c_[np.zeros(3), cols / max(h, w) * scale, rows / max(h, w) * scale]
    got = photo_albedo("coffee", pts, np.tile([1.0, 0, 0], (3, 1)), scale, 1.0, (0, 0, 0),
                       (1, 1, 1))
    np.testing.assert_allclose(got, img[rows, cols], atol=1e-6)
    # --photo-textures and --exact-depth need --variety
    for flag in ("--photo-textures", "--exact-depth"):
        r = CliRunner().invoke(main, ["synth", "--out", str(tmp_path / "q"), flag])
        assert r.exit_code == 2 and "add --variety" in r.output, r.output
