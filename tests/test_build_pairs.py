"""build-pairs: labels judged against the synthetic ground truth, real data, determinism,
resume after kill -9, bad input reported in the manifest."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from p2data import schema
from p2data.config import BuildPairsConfig
from p2data.errors import InputError
from p2data.geometry.fusion import plane_normals
from p2data.stages.pairs import build_pairs
from tests.label_truth import judge_shard


def cfg(root, out, **kw) -> BuildPairsConfig:
    base = {"root": root, "scene": kw.pop("scene", "synth"), "out_dir": out}
    return BuildPairsConfig.from_preset(kw.pop("preset", "p2net"), **base, **kw)


def test_layout_and_manifest(synth_pairs):
    m = json.loads((synth_pairs / "manifest.json").read_text())
    s = m["scenes"]["synth"]["all"]
    assert [x["path"] for x in s["shards"]] == ["synth/seq-01.h5", "synth/seq-02.h5"]
    assert [x["split"] for x in s["shards"]] == ["train", "test"]
    for x in s["shards"]:
        assert x["sha256"] == schema.file_sha256(synth_pairs / x["path"])
        assert x["pairs"] == 8 and x["fragments"] == 2  # 8 frames, chunks of 5 -> 5 + 3
    assert set(m["versions"]) >= {"numpy", "open3d", "opencv", "h5py"}
    assert s["config"]["depth_tolerance_m"] == 0.03 and len(s["input_digest"]) == 64
    with h5py.File(synth_pairs / "synth/seq-01.h5") as f:
        a = schema.read_attrs(f)
        assert a["format"] == "p2data.shard" and a["format_version"] == 3
        assert a["safe_radius_px"] == 12.0 and a["safe_radius_m"] == 0.015
        assert a["config"]["calibration"] == "registered" and a["split"] == "train"
        np.testing.assert_array_equal(f["fragments/source_frames"][()], [[0, 4], [5, 7]])
        assert f["pairs/depth_units"].shape == (8, 480, 640) and a["depth_units_per_m"] == 1000
        assert f["pairs/image_offsets"].shape == (9,) and "pairs/image" not in f
    assert schema.validate(synth_pairs / "synth/seq-01.h5") == []
    # The images are the source's PNG files, byte for byte; depth is in its millimetres.
    r = schema.ShardReader(synth_pairs / "synth/seq-01.h5")
    p = r[3]
    assert r.image_bytes(3)[:8] == b"\x89PNG\r\n\x1a\n" and p.image.shape == (480, 640, 3)
    assert p.depth.dtype == np.float32 and np.allclose(p.depth * 1000, np.rint(p.depth * 1000),
                                                       atol=1e-3)


def test_shards_store_the_source_files_and_depth_within_half_a_millimetre(synth_root,
                                                                          tmp_path):
    from p2data.datasets.sevenscenes import open_scene

    build_pairs(cfg(synth_root, tmp_path))
    r = schema.ShardReader(tmp_path / "synth/seq-01.h5")
    scene = open_scene(synth_root, "synth")
    for i in (0, 5):
        frame = scene.read_frame("seq-01", r[i].frame)
        assert r.image_bytes(i) == (synth_root / "synth" / r[i].image_name).read_bytes()
        np.testing.assert_array_equal(r[i].image, frame.color)
        d, want = r[i].depth, frame.depth_color_m
        assert np.array_equal(d > 0, want > 0)
        assert np.abs(d - want).max() <= 0.0005 + 1e-6


def test_labels_agree_with_the_true_mesh(synth_pairs, synth_root):
    j = judge_shard(synth_pairs / "synth/seq-01.h5", synth_root / "synth")
    assert len(j["dist_m"]) > 100_000
    assert (j["dist_m"] < 0.01).mean() >= 0.99
    assert np.median(j["reproj_px"]) <= 0.5
    assert j["occluded"].mean() < 0.005


def test_raw_calibration_shows_its_misalignment(synth_root, tmp_path):
    build_pairs(cfg(synth_root, tmp_path, calibration="raw"))
    j = judge_shard(tmp_path / "synth/seq-01.h5", synth_root / "synth")
    # One K = 585 and the depth camera's pose for the colour image: labels land far off.
    assert np.median(j["reproj_px"]) > 5.0
    assert (j["dist_m"] < 0.01).mean() < 0.5


def test_no_point_twice_and_pixels_inside_border(synth_pairs):
    r = schema.ShardReader(synth_pairs / "synth/seq-02.h5")
    assert len(r) > 0 and all(len(r[i].point) for i in range(len(r)))  # something to check
    for i in range(len(r)):
        p = r[i]
        assert len(np.unique(p.point)) == len(p.point)
        assert p.pixel.min() >= 5.0 and p.pixel[:, 0].max() <= 639 - 5 and \
            p.pixel[:, 1].max() <= 479 - 5
        assert np.abs(p.depth_residual).max() <= 0.03 + 1e-6


@pytest.mark.slow
def test_tsdf_fragments_are_not_empty_and_on_the_surface(synth_root, tmp_path):
    build_pairs(cfg(synth_root, tmp_path, preset="tsdf", frames_per_fragment=4,
                    frames_per_shard=8))
    with h5py.File(tmp_path / "synth/seq-01.h5") as f:
        off = f["fragments/offsets"][()]
        assert len(off) == 3 and np.all(np.diff(off) > 1000)
    j = judge_shard(tmp_path / "synth/seq-01.h5", synth_root / "synth")
    assert (j["dist_m"] < 0.01).mean() >= 0.999
    assert j["occluded"].mean() <= 0.001
    assert np.median(j["dist_m"]) < 0.005
    # The cause, directly: without the facing test (and with the 3 cm depth test of the
    # back-projected preset) back faces and grazing points come back.
    build_pairs(cfg(synth_root, tmp_path / "loose", preset="tsdf", frames_per_fragment=4,
                    frames_per_shard=8, min_view_cos=-1.0, depth_tolerance_m=0.03))
    loose = judge_shard(tmp_path / "loose/synth/seq-01.h5", synth_root / "synth")
    assert loose["occluded"].mean() > 3 * max(j["occluded"].mean(), 1e-4)
    assert (loose["dist_m"] < 0.01).mean() < 0.995


@pytest.mark.slow
@pytest.mark.parametrize("seed, frames, preset, without", [
    # Seed 1: TSDF labels with the TSDF gradient alone as the normal miss the bar.
    (1, 10, "tsdf", {"plane_normal_radius_m": 0.0}),
    # Seed 3: a near object with missing depth; without the line-of-sight test the
    # background behind it is labelled in both presets. 20 frames: a 10-frame TSDF
    # fragment with 2 mm noise reaches 99.89 % within 1 cm on this scene (20: 99.96 %).
    (3, 20, "p2net", {"free_space_near_m": 0.0}),
])
def test_labels_meet_the_bar_clean_and_with_2mm_noise(tmp_path, seed, frames, preset, without):
    # Synthetic scenes with exact truth; 2 mm depth noise, constant over depth (the set-up
    # of issue 9's figures; a Kinect-like z^2 model at 2 mm / 1 m is 18 mm at 3 m, beyond
    # the 1 cm bar itself). Both presets meet the bar, clean and noisy; the rule named in
    # ``without`` is what the scene needs (docs/benchmarks-history.md, "TSDF labels").
    from p2data.config import SynthConfig
    from p2data.synth import synth_scene

    def at_bar(j):
        return (j["dist_m"] < 0.01).mean() >= 0.999 and j["occluded"].mean() <= 0.001

    judged = {}
    for noise in (0.0, 0.002):
        root = tmp_path / f"noise{noise}"
        synth_scene(SynthConfig(out_dir=root, scene="synth", num_sequences=1,
                                frames_per_sequence=frames,
                                seed=seed, depth_noise_sigma_m=noise,
                                depth_noise_model="constant"))
        runs = [("tsdf", {}), ("p2net", {})] + ([] if noise else [(preset, without)])
        for name, kw in runs:
            out = tmp_path / f"{name}{noise}{len(kw)}"
            build_pairs(cfg(root, out, preset=name, split="all", **kw))
            judged[name, noise, len(kw)] = judge_shard(out / "synth/seq-01.h5", root / "synth")
    for key, j in judged.items():
        assert len(j["dist_m"]) > 100_000, key
        assert at_bar(j) == (key != (preset, 0.0, 1)), (key, (j["dist_m"] < 0.01).mean(),
                                                         j["occluded"].mean())


def test_constant_depth_noise_model():
    from p2data.synth.room import simulate_kinect_depth

    z = np.full((60, 80), 3.0)
    cos = np.ones_like(z)
    mm = {m: simulate_kinect_depth(z, cos, np.random.default_rng(0), 0.002, m)
          for m in ("constant", "quadratic")}
    for m, want_mm in (("constant", 2.0), ("quadratic", 18.0)):
        d = mm[m][:, :-8].astype(float)  # the right band is invalid, as in 7-Scenes
        d = d[d > 0]
        assert abs(d.std() - want_mm) < 0.15 * want_mm, (m, d.std())
        assert abs(d.mean() - 3000) < 1.0
    with pytest.raises(ValueError, match="noise_model"):
        simulate_kinect_depth(z, cos, np.random.default_rng(0), 0.002, "linear")


def test_plane_normals_fit_the_local_plane():
    # Two planes meeting at a fold (a 1.5 cm grid, as fragment points), normals given
    # tilted by 15 degrees towards +x (as a TSDF gradient near an edge can be).
    g = np.arange(-0.3, 0.3, 0.015)
    u, v = np.meshgrid(g, g)
    floor = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], 1)  # normal +z
    wall = np.stack([np.full(u.size, 0.4), u.ravel(), v.ravel() + 0.35], 1)  # normal -x
    pts = np.concatenate([floor, wall])
    t = np.radians(15)
    tilted = np.concatenate([np.tile([np.sin(t), 0, np.cos(t)], (len(floor), 1)),
                             np.tile([-np.cos(t), 0, np.sin(t)], (len(wall), 1))])
    n = plane_normals(pts, 0.03, tilted)
    truth = np.concatenate([np.tile([0, 0, 1.0], (len(floor), 1)),
                            np.tile([-1.0, 0, 0], (len(wall), 1))])
    assert np.degrees(np.arccos(np.clip((n * truth).sum(1), -1, 1))).max() < 0.01
    # A point with fewer than 3 neighbours keeps the normal it was given.
    lone = plane_normals(np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]]), 0.03,
                         np.tile([0, 0, 1.0], (3, 1)))
    np.testing.assert_array_equal(lone, np.tile([0, 0, 1.0], (3, 1)))
    with pytest.raises(ValueError, match="radius_m"):
        plane_normals(pts, 0.0, tilted)


def test_cross_pairs_never_use_their_own_fragment(synth_root, tmp_path):
    build_pairs(cfg(synth_root, tmp_path, preset="cross", across_sequences=False,
                    frames_per_fragment=2, min_overlap=0.1))
    with h5py.File(tmp_path / "synth/seq-01.h5") as f:
        frames = f["pairs/frame"][()]
        src = f["fragments/source_frames"][()][f["pairs/fragment"][()]]
        assert len(frames) > 0
        assert not np.any((src[:, 0] <= frames) & (frames <= src[:, 1]))
        assert np.all(f["pairs/overlap"][()] >= 0.1)


def test_real_sample_cross_sequence_residual(real_root, tmp_path):
    build_pairs(cfg(real_root, tmp_path, scene="stairs", preset="cross", split="train",
                    min_overlap=0.05))
    res = []
    for seq, other in (("seq-02", b"seq-03"), ("seq-03", b"seq-02")):
        with h5py.File(tmp_path / f"stairs/{seq}.h5") as f:
            assert f["pairs/frame"].shape[0] == 3  # every frame paired across sequences
            assert list(f["fragments/sequence"][()]) == [other]
        res.append(schema.ShardReader(tmp_path / f"stairs/{seq}.h5").depth_residuals())
    res = np.concatenate(res)
    assert len(res) > 5000
    assert np.median(np.abs(res)) < 0.015


def test_real_sample_own_pairs_build_and_verify(real_root, tmp_path):
    paths = build_pairs(cfg(real_root, tmp_path, scene="stairs", split="all"))
    assert [p.name for p in paths] == ["seq-02.h5", "seq-03.h5", "seq-01.h5", "manifest.json"]
    for p in paths[:-1]:
        assert schema.validate(p) == []
        with h5py.File(p) as f:
            assert f["pairs/frame"].shape[0] == 3
    # The sample is 3 of stairs' 500 frames per sequence: the manifest says so.
    counts = json.loads(paths[-1].read_text())["scenes"]["stairs"]["all"]["frame_counts"]
    assert [(c["sequence"], c["frames_found"], c["frames_expected"], c["complete"])
            for c in counts] == [("seq-02", 3, 500, False), ("seq-03", 3, 500, False),
                                 ("seq-01", 3, 500, False)]


@pytest.mark.slow
def test_same_content_for_one_and_two_workers(synth_root, tmp_path):
    # 4 shards for 2 workers: each worker builds and writes whole shards.
    a = build_pairs(cfg(synth_root, tmp_path / "w1", split="all", frames_per_shard=5))
    b = build_pairs(cfg(synth_root, tmp_path / "w2", split="all", frames_per_shard=5,
                        workers=2))
    assert [p.name for p in a] == [p.name for p in b]
    assert len(a) == 5  # two parts per sequence + manifest
    for pa, pb in zip(a[:-1], b[:-1], strict=True):
        assert schema.content_hash(pa) == schema.content_hash(pb)
        assert pa.read_bytes() == pb.read_bytes()
    # 1 shard for 2 workers: they label its chunks, this process writes it.
    one = build_pairs(cfg(synth_root, tmp_path / "c1", split="all", sequences=("seq-01",)))
    two = build_pairs(cfg(synth_root, tmp_path / "c2", split="all", sequences=("seq-01",),
                          workers=2))
    assert schema.content_hash(one[0]) == schema.content_hash(two[0])
    assert one[0].read_bytes() == two[0].read_bytes()


def test_reading_and_writing_threads_change_no_byte(synth_root, tmp_path, monkeypatch):
    from p2data.errors import InputError
    from p2data.stages.pairs.write import build_threads

    out = {}
    for how in ("0", "1"):  # 4 chunks a shard: frames read ahead, chunks queued for writing
        monkeypatch.setenv("P2DATA_BUILD_THREADS", how)
        out[how] = build_pairs(cfg(synth_root, tmp_path / how, split="all",
                                   frames_per_fragment=2))
    for a, b in zip(out["0"][:-1], out["1"][:-1], strict=True):
        assert schema.content_hash(a) == schema.content_hash(b)
        assert a.read_bytes() == b.read_bytes()  # the files too (chunks zeroed when made)
        assert h5py.File(a)["fragments/offsets"].shape[0] == 4 + 1
    # A registration that fails in the reading thread (the second sequence's frames)
    # fails the build as it does without threads: the first shard complete, no other file.
    import p2data.datasets.base as base

    real, calls = base.register_depth, {"n": 0}

    def broken(*a, **k):
        calls["n"] += 1
        if calls["n"] > 8:  # seq-01 has 8 frames, each registered once
            raise RuntimeError("registration failed")
        return real(*a, **k)

    monkeypatch.setattr(base, "register_depth", broken)
    for how in ("0", "1"):
        monkeypatch.setenv("P2DATA_BUILD_THREADS", how)
        calls["n"] = 0
        out_dir = tmp_path / f"broken{how}"
        with pytest.raises(RuntimeError, match="registration failed"):
            build_pairs(cfg(synth_root, out_dir, split="all", frames_per_fragment=2))
        assert sorted(p.name for p in (out_dir / "synth").iterdir()) == ["seq-01.h5"]
        assert schema.validate(out_dir / "synth/seq-01.h5") == []
    # auto: threads when the machine has cores beyond the build's workers
    monkeypatch.setenv("P2DATA_BUILD_THREADS", "auto")
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    c = cfg(synth_root, tmp_path / "x", split="all")
    assert build_threads(c) and not build_threads(dataclasses.replace(c, workers=2))
    monkeypatch.setenv("P2DATA_BUILD_THREADS", "yes")
    with pytest.raises(InputError, match="P2DATA_BUILD_THREADS"):
        build_threads(c)


@pytest.mark.slow
def test_a_worker_killed_mid_shard_leaves_no_partial_shard(synth_root, tmp_path):
    """SIGKILL to the worker that is writing a shard: the build stops with a clear error, no
    file under a final name is incomplete, and a re-run resumes to the clean build."""
    out = tmp_path / "killed"
    args = [sys.executable, "-m", "p2data_cli.main", "build-pairs", "--root", str(synth_root),
            "--scene", "synth", "--split", "all", "--frames-per-shard", "5", "--workers", "2",
            "--out", str(out), "-q"]
    proc = subprocess.Popen(args, cwd=Path(__file__).parents[1], stderr=subprocess.PIPE,
                            text=True)
    victim, deadline = None, time.time() + 120
    while victim is None and time.time() < deadline and proc.poll() is None:
        victim = _writer_of_a_temporary_shard(out / "synth")
        time.sleep(0.005)
    assert victim is not None, "no worker was seen writing a shard"
    os.kill(victim, signal.SIGKILL)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2 and "a build worker died" in err, err[-2000:]
    for p in (out / "synth").glob("*.h5"):
        assert schema.validate(p) == [], p  # whatever has a final name is complete
    resumed = build_pairs(cfg(synth_root, out, split="all", frames_per_shard=5, workers=2))
    clean = build_pairs(cfg(synth_root, tmp_path / "clean", split="all", frames_per_shard=5))
    assert not list((out / "synth").glob(".*.tmp"))
    for pa, pb in zip(clean[:-1], resumed[:-1], strict=True):
        assert schema.content_hash(pa) == schema.content_hash(pb)


def _writer_of_a_temporary_shard(folder: Path) -> int | None:
    """The pid of a process holding a ``.*.tmp`` shard of ``folder`` open."""
    for fd_dir in Path("/proc").glob("[0-9]*/fd"):
        try:
            for fd in fd_dir.iterdir():
                target = os.readlink(fd)
                if target.startswith(str(folder)) and target.endswith(".tmp"):
                    return int(fd_dir.parent.name)
        except OSError:
            continue
    return None


def test_workers_of_a_backprojection_build_do_not_import_open3d():
    # A worker imports build_pairs (forked from a forkserver that preloaded the build's
    # modules); open3d (0.6 s of a start) is only needed for TSDF fusion and by the main
    # process's manifest.
    code = ("import sys, p2data.stages.pairs, p2data.geometry.fusion, "
            "p2data.stages.pairs.preload; sys.exit('open3d' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_rerun_skips_complete_shards_and_overwrite_rebuilds(synth_root, tmp_path):
    c = cfg(synth_root, tmp_path)
    p = build_pairs(c)[0]
    t = p.stat().st_mtime_ns
    build_pairs(c)
    assert p.stat().st_mtime_ns == t
    build_pairs(cfg(synth_root, tmp_path, overwrite=True))
    assert p.stat().st_mtime_ns != t
    # A different config is another build: refused, then replaced with overwrite.
    with pytest.raises(InputError, match="another build.*border_px: 5.0 there, 20.0 now"):
        build_pairs(cfg(synth_root, tmp_path, border_px=20.0))
    build_pairs(cfg(synth_root, tmp_path, border_px=20.0, overwrite=True))
    with h5py.File(p) as f:
        assert schema.read_attrs(f)["config"]["border_px"] == 20.0


def test_rerun_rebuilds_a_shard_whose_split_changed(synth_root, tmp_path):
    # The same frames under another split (seq-02 moved from TestSplit to TrainSplit) are
    # not a finished shard: the shard records its split, so it is rebuilt, not kept.
    root = tmp_path / "root"
    shutil.copytree(synth_root, root)
    c = cfg(root, tmp_path / "out", split="all")
    p = next(p for p in build_pairs(c) if p.name == "seq-02.h5")
    with h5py.File(p) as f:
        assert schema.read_attrs(f)["split"] == "test"
    (root / "synth" / "TrainSplit.txt").write_bytes(b"sequence1\r\nsequence2\r\n")
    (root / "synth" / "TestSplit.txt").write_bytes(b"")
    build_pairs(c)
    with h5py.File(p) as f:
        assert schema.read_attrs(f)["split"] == "train"


@pytest.mark.slow
def test_resume_after_kill_equals_clean_build(synth_root, tmp_path):
    clean = build_pairs(cfg(synth_root, tmp_path / "clean", split="all", frames_per_shard=5))
    out = tmp_path / "killed"
    script = (
        "from p2data.config import BuildPairsConfig as B;"
        "from p2data.stages.pairs import build_pairs;"
        f"build_pairs(B.from_preset('p2net', root={str(synth_root)!r}, scene='synth', "
        f"out_dir={str(out)!r}, split='all', frames_per_shard=5))"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])}
    proc = subprocess.Popen([sys.executable, "-c", script], env=env)
    # Kill -9 as soon as the first of four shards is complete (the next one is under way).
    deadline = time.time() + 120
    while time.time() < deadline and not (out / "synth/seq-01-part000.h5").exists():
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (out / "synth/seq-01-part000.h5").exists()
    assert not (out / "manifest.json").exists()
    resumed = build_pairs(cfg(synth_root, out, split="all", frames_per_shard=5))
    assert not list((out / "synth").glob(".*.tmp"))
    for pa, pb in zip(clean[:-1], resumed[:-1], strict=True):
        assert schema.content_hash(pa) == schema.content_hash(pb)
    sa = json.loads(clean[-1].read_text())["scenes"]["synth"]["all"]["shards"]
    sb = json.loads(resumed[-1].read_text())["scenes"]["synth"]["all"]["shards"]
    assert [s["input_digest"] for s in sa] == [s["input_digest"] for s in sb]


def test_bad_frames_are_reported_in_the_manifest(synth_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(synth_root, root)
    (root / "synth/seq-01/frame-000001.pose.txt").write_text("nan " * 16)
    (root / "synth/seq-01/frame-000006.depth.png").write_bytes(b"broken")
    with pytest.raises(Exception, match="frame-000001.pose.txt"):
        build_pairs(cfg(root, tmp_path / "fail"))
    build_pairs(cfg(root, tmp_path / "skip", on_error="skip"))
    s = json.loads((tmp_path / "skip/manifest.json").read_text())["scenes"]["synth"]["train"]
    assert s["dropped_counts"] == {"frame:corrupt_png": 1, "frame:invalid_pose": 1}
    paths = sorted(d["path"] for d in s["dropped"])
    assert paths[0].endswith("frame-000001.pose.txt") and paths[1].endswith(
        "frame-000006.depth.png")
    with h5py.File(tmp_path / "skip/synth/seq-01.h5") as f:
        assert sorted(f["pairs/frame"][()]) == [0, 2, 3, 4, 5, 7]


def test_missing_root_suggests_synth(tmp_path):
    with pytest.raises(Exception, match=r"dataset root does not exist.*p2data synth"):
        build_pairs(cfg(tmp_path / "nowhere", tmp_path / "out"))
