"""The failures bench/faults.py found (issue 53), each as a plain test: damaged shards given
to every command that reads them, a disk that fills mid-build, the same bytes under other
BLAS kernels; and CI's short, seeded run of the bench itself."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from p2data import build_manifest, schema
from p2data.geometry.transforms import compose, invert_rigid, orthonormalize_rotation
from p2data_cli.main import main

REPO = Path(__file__).parents[1]


@pytest.fixture()
def build_copy(synth_pairs, tmp_path) -> Path:
    """A writable copy of the synth build: synth/seq-01.h5 (train), seq-02.h5 (test)."""
    shutil.copytree(synth_pairs, tmp_path / "b")
    return tmp_path / "b"


def _one_line(r, shard: Path) -> None:
    """Exit 2, one ``error:`` line naming the shard, no traceback."""
    assert r.exit_code == 2, r.output
    errors = [line for line in r.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and shard.name in errors[0], r.output
    assert "Traceback" not in r.output


def test_an_export_refuses_a_shard_with_a_dataset_missing(build_copy, tmp_path):
    # found: export --to 2d3dmatr on a shard without pairs/K raised KeyError (a traceback)
    shard = build_copy / "synth/seq-01.h5"
    with h5py.File(shard, "r+") as f:
        del f["pairs/K"]
    for to in ("2d3dmatr", "p2net"):
        r = CliRunner().invoke(main, ["-q", "export", "--to", to, "--shards", str(shard),
                                      "--out", str(tmp_path / to)])
        _one_line(r, shard)
        assert "damaged shard: missing dataset pairs/K" in r.output
        assert not (tmp_path / to).exists() or not any((tmp_path / to).iterdir())


def test_training_refuses_a_shard_whose_rows_disagree(build_copy, tmp_path):
    # found: p2net-train trained on a shard whose fragments/colors had one row too few
    pytest.importorskip("torch")
    from p2data_cli.p2net import train_main

    shard = build_copy / "synth/seq-01.h5"
    with h5py.File(shard, "r+") as f:
        colors = f["fragments/colors"][()]
        del f["fragments/colors"]
        f.create_dataset("fragments/colors", data=colors[:-1])
    r = CliRunner().invoke(train_main, ["--shards", str(shard), "--steps", "1", "--out",
                                        str(tmp_path / "run"), "--preset", "cpu", "-q"])
    _one_line(r, shard)
    assert "fragments/colors" in r.output and "inconsistent" in r.output


def test_a_shard_that_changed_after_its_build_is_refused_where_it_is_read(build_copy,
                                                                          tmp_path):
    # found: an export read a shard whose bytes no longer matched its manifest's sha256
    shard = build_copy / "synth/seq-01.h5"
    with h5py.File(shard, "r+") as f:
        f.attrs["dropped"] = 0  # structurally fine, but not the file the build wrote
    r = CliRunner().invoke(main, ["-q", "export", "--to", "kapture", "--shards", str(shard),
                                  "--out", str(tmp_path / "k")])
    _one_line(r, shard)
    assert "changed after it was built" in r.output
    with pytest.raises(schema.DamagedShard, match="changed after it was built"):
        len(schema.ShardReader(shard))


def test_verify_exits_2_with_one_line_after_listing_the_problems(build_copy):
    # found: inspect --verify exited 1, outside the rule "exit 0, or 2 with one line"
    shard = build_copy / "synth/seq-02.h5"
    with h5py.File(shard, "r+") as f:
        K = f["pairs/K"][()]
        K[0, 0, 0] = np.nan
        f["pairs/K"][...] = K
    r = CliRunner().invoke(main, ["-q", "inspect", "--verify", str(shard)])
    _one_line(r, shard)
    assert "verify      PROBLEMS" in r.output and "  ! " in r.output


def _tmpfs(path: Path, size: int) -> bool:
    path.mkdir(parents=True)
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


@pytest.mark.slow
def test_a_disk_that_fills_mid_build_gives_one_line(synth_root, synth_pairs, tmp_path):
    # found: on a full tmpfs, h5py's finalisers printed dozens of tracebacks ("Exception
    # ignored in ... __dealloc__") before the error, whose HDF5 message held a newline
    mnt = tmp_path / "disk"
    size = (synth_pairs / "synth/seq-01.h5").stat().st_size + 300_000  # the 2nd shard fails
    if not _tmpfs(mnt, size):
        pytest.skip("cannot mount a tmpfs here (needs root): the disk-full case is not run")
    try:
        r = subprocess.run([sys.executable, "-m", "p2data_cli.main", "build-pairs", "--root",
                            str(synth_root), "--scene", "synth", "--split", "all", "--out",
                            str(mnt / "out"), "-q"], capture_output=True, text=True,
                           timeout=600, cwd=REPO)
        assert r.returncode == 2, r.stderr[-2000:]
        lines = [line for line in r.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:"), r.stderr[-3000:]
        assert "No space left on device" in lines[0] and "re-run resumes" in lines[0]
        assert not [p for p in (mnt / "out").rglob("*") if p.name.startswith(".")]
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


def test_compose_and_the_nearest_rotation_need_no_blas():
    rng = np.random.default_rng(3)
    A, B = rng.normal(size=(5, 4, 4)), rng.normal(size=(5, 4, 4))
    np.testing.assert_allclose(compose(A, B), A @ B, rtol=0, atol=1e-14)
    assert compose(A[0], B[0, :, :1]).shape == (4, 1)
    with pytest.raises(ValueError, match=r"\(4, 4\) and \(3, 4\)"):
        compose(A[0], B[0, :3])
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    np.testing.assert_array_equal(compose(T, invert_rigid(T)), np.eye(4))
    R = np.array([[0.99, 0.01, 0.02], [-0.011, 1.001, 0.003], [0.0, 0.002, 0.998]])
    U, _, Vt = np.linalg.svd(R)
    Q = orthonormalize_rotation(R)
    np.testing.assert_allclose(Q, U @ Vt, rtol=0, atol=1e-15)
    assert np.abs(Q.T @ Q - np.eye(3)).max() < 1e-15
    with pytest.raises(ValueError, match="positive determinant"):
        orthonormalize_rotation(-np.eye(3))


TUM = REPO / "tests/data/real_tum"


def _hashes(out: Path, env: dict) -> dict[str, str]:
    """Content hashes of the real stairs sample's build and the real TUM sample's."""
    import os

    builds = [["--root", str(REPO / "tests/data/real_7scenes"), "--scene", "stairs"],
              ["--dataset", "tum", "--root", str(TUM), "--scene", "rgbd_dataset_freiburg1_xyz",
               "--frames-per-fragment", "1", "--frames-per-shard", "2"]]
    for k, args in enumerate(builds):
        r = subprocess.run([sys.executable, "-m", "p2data_cli.main", "build-pairs", *args,
                            "--split", "all", "--out", str(out / str(k)), "-q"],
                           capture_output=True, text=True, timeout=600, cwd=REPO,
                           env={**os.environ, **env})
        assert r.returncode == 0, r.stderr[-2000:]
    return {p.relative_to(out).as_posix(): schema.content_hash(p)
            for p in sorted(out.rglob("*.h5"))}


@pytest.mark.slow
def test_the_same_bytes_under_blas_kernels_with_and_without_fma(tmp_path):
    # found: Prescott's kernel (no FMA) gave other poses and labels than Haswell's (FMA):
    # the 4x4 products and the SVD of every pose went through BLAS, and TUM's slerp
    # through BLAS's dot product
    fma = _hashes(tmp_path / "fma", {"OPENBLAS_CORETYPE": "Haswell"})
    assert len(fma) == 6  # stairs: 3 sequences; TUM: 3 shards of 2 frames
    assert fma == _hashes(tmp_path / "sse3", {"OPENBLAS_CORETYPE": "Prescott"})
    assert fma == _hashes(tmp_path / "numpy", {"P2DATA_KERNELS": "numpy",
                                               "OPENBLAS_CORETYPE": "Prescott"})


@pytest.mark.slow
@pytest.mark.parametrize("classes", ["inputs,shards", "kills,concurrent,resources,bytes,soak"])
def test_the_short_fault_bench_finds_nothing(tmp_path, classes):
    """CI's version of bench/faults.py: a few seeded cases of every class, run as written
    (in two halves, which the suite's test processes run side by side)."""
    out = tmp_path / "faults.json"
    r = subprocess.run([sys.executable, "bench/faults.py", "--work", str(tmp_path / "w"),
                        "--out", str(out), "--short", "--seed", "0", "--only", classes],
                       capture_output=True, text=True, timeout=1200, cwd=REPO)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    doc = json.loads(out.read_text())
    assert list(doc["classes"]) == classes.split(",")
    assert all(c["cases"] for c in doc["classes"].values())


def test_a_corrupt_deflate_stream_in_a_7scenes_zip_is_one_line(real_root, tmp_path):
    # found: a flipped byte in a deflated member of the scene's zip raised zlib.error
    import io
    import struct
    import zipfile

    from p2data.synth.layouts import pack_7scenes_zip

    z = pack_7scenes_zip(real_root / "stairs", tmp_path / "root" / "stairs.zip")
    raw = bytearray(z.read_bytes())

    def data_start(buf: bytes, info: zipfile.ZipInfo) -> int:
        name_len, extra_len = struct.unpack("<HH", buf[info.header_offset + 26:
                                                      info.header_offset + 30])
        return info.header_offset + 30 + name_len + extra_len

    with zipfile.ZipFile(z) as outer:
        seq = outer.getinfo("stairs/seq-01.zip")  # stored: its bytes lie in place
        start = data_start(raw, seq)
        inner_bytes = bytes(raw[start:start + seq.file_size])
        with zipfile.ZipFile(io.BytesIO(inner_bytes)) as inner:
            first = [m for m in inner.infolist() if m.filename.endswith("depth.png")][0]
            assert first.compress_type == zipfile.ZIP_DEFLATED
            pos = start + data_start(inner_bytes, first) + 2  # inside the deflate stream
    raw[pos] ^= 0xFF
    z.write_bytes(bytes(raw))
    r = CliRunner().invoke(main, ["-q", "build-pairs", "--root", str(tmp_path / "root"),
                                  "--scene", "stairs", "--split", "all", "--out",
                                  str(tmp_path / "out")])
    _one_line(r, z)


def test_training_stops_with_one_line_on_a_corrupt_image_chunk(build_copy, tmp_path):
    # found: with the first image reaching into a chunk that fails HDF5's checksum, the
    # structural check itself raised (an OSError traceback from the trainer); and a pair
    # read later in training meets the same: one line naming the shard
    pytest.importorskip("torch")
    from p2data_cli.p2net import train_main

    shard = build_copy / "synth/seq-01.h5"
    (build_copy / "manifest.json").unlink()  # no sha256 to compare: the checksum finds it
    with h5py.File(shard) as f:
        chunks = f["pairs/image_bytes"].id.get_num_chunks()
        offsets = [f["pairs/image_bytes"].id.get_chunk_info(k).byte_offset
                   for k in range(chunks)]
    raw = bytearray(shard.read_bytes())
    for off in offsets[1:]:  # every image reaches into a chunk after the first
        raw[off + 50] ^= 0x01
    shard.write_bytes(bytes(raw))
    r = CliRunner().invoke(train_main, ["--shards", str(shard), "--steps", "1", "--out",
                                        str(tmp_path / "run"), "--preset", "cpu", "-q"])
    _one_line(r, shard)
    assert "stored data is corrupt" in r.output
    # Only the last chunk damaged: the check passes, reading the last pair's image fails
    shutil.copy(build_copy / "synth/seq-02.h5", shard)
    raw = bytearray(shard.read_bytes())
    with h5py.File(shard) as f:
        ds = f["pairs/image_bytes"]
        raw[ds.id.get_chunk_info(ds.id.get_num_chunks() - 1).byte_offset + 50] ^= 0x01
    shard.write_bytes(bytes(raw))
    reader = schema.ShardReader(shard)
    reader.image(0)
    with pytest.raises(schema.DamagedShard, match=r"seq-01.h5: stored data is corrupt"):
        reader.image(len(reader) - 1)


def test_a_sequence_whose_every_frame_is_skipped_gives_an_empty_shard_that_verifies(
        rgbdscenes_root, tmp_path):
    # found: a shard without pairs (every pose of scene_01 unreadable, --on-error skip)
    # crashed the validator (reshape of an empty array), so inspect --verify and the
    # readers' check too
    root = tmp_path / "root"
    shutil.copytree(rgbdscenes_root, root)
    pose = root / "rgbd-scenes-v2/pc/01.pose"
    pose.write_text(" ".join(pose.read_text().split()[:20]) + "\n")
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["-q", "build-pairs", "--dataset", "rgbdscenes", "--root",
                                  str(root), "--scene", "rgbd-scenes-v2", "--split", "all",
                                  "--on-error", "skip", "--out", str(out)])
    assert r.exit_code == 0, r.output
    empty = out / "rgbd-scenes-v2/scene_01.h5"
    assert schema.validate(empty) == [] and len(schema.ShardReader(empty)) == 0
    dropped = json.loads((out / "manifest.json").read_text())["scenes"]["rgbd-scenes-v2"][
        "all"]["dropped"]
    assert any("01.pose" in d.get("path", "") for d in dropped)
    r = CliRunner().invoke(main, ["-q", "inspect", "--verify", str(empty)])
    assert r.exit_code == 0 and "verify      OK" in r.output


def test_a_folder_frame_without_its_colour_image_is_reported_not_dropped(tmp_path):
    # found: --dataset folder listed frames by their colour files, so a frame whose colour
    # image was deleted vanished from the build (exit 0, no skip recorded)
    from p2data.config import SynthConfig
    from p2data.synth import synth_scene

    synth_scene(SynthConfig(out_dir=tmp_path / "root", scene="s", num_sequences=1,
                            frames_per_sequence=4, seed=2, layout="folder"))
    (tmp_path / "root/s/seq-01/frame-000001.color.png").unlink()
    args = ["-q", "build-pairs", "--dataset", "folder", "--root", str(tmp_path / "root"),
            "--scene", "s", "--split", "all"]
    r = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "a")])
    assert r.exit_code == 2 and "frame-000001.color.png: file is missing" in r.output
    r = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "b"), "--on-error", "skip"])
    assert r.exit_code == 0, r.output
    entry = json.loads((tmp_path / "b/manifest.json").read_text())["scenes"]["s"]["all"]
    assert entry["frame_counts"][0]["frames_found"] == 4
    assert [d["frame_index"] for d in entry["dropped"]] == [1]


def _refused_stairs(root: Path) -> list[str]:
    """build-pairs on the (damaged) stairs copy in a subprocess, as a user runs it: it
    exits 2; its stderr lines less our own warnings (3 of the sample's 500 frames)."""
    r = subprocess.run([sys.executable, "-m", "p2data_cli.main", "build-pairs", "--root",
                        str(root), "--scene", "stairs", "--split", "all", "--out",
                        str(root.parent / "out"), "-q"], capture_output=True, text=True,
                       timeout=300, cwd=REPO)
    assert r.returncode == 2, r.stderr
    return [line for line in r.stderr.splitlines() if "WARNING p2data" not in line]


def test_a_png_failing_its_crc_is_one_line_before_libpng_speaks(real_copy):
    # found: a flipped byte in a PNG's image data made libpng print "libpng error: ..."
    # on stderr beside our error line; every chunk's CRC is checked first now
    p = real_copy / "stairs/seq-02/frame-000001.color.png"
    raw = bytearray(p.read_bytes())
    raw[85] ^= 0x93
    p.write_bytes(bytes(raw))
    lines = _refused_stairs(real_copy)
    assert len(lines) == 1 and lines[0].startswith("error:"), lines
    assert "frame-000001.color.png: PNG chunk 'IDAT'" in lines[0] and "fails its CRC" in lines[0]


def test_a_scannet_export_without_depth_images_is_one_line(tmp_path):
    # found: the exported scan's size probe read its first frame with cv2.imread, which
    # printed OpenCV's own "[ WARN ...] imread_(...)" on stderr before our error line
    from p2data.config import SynthConfig
    from p2data.synth import synth_scene

    synth_scene(SynthConfig(out_dir=tmp_path / "scans", scene="synth", num_sequences=1,
                            frames_per_sequence=3, seed=4, layout="scannet"))
    scan = next(p for p in (tmp_path / "scans").iterdir() if p.is_dir())
    for f in (scan / "depth").iterdir():
        f.unlink()
    r = subprocess.run([sys.executable, "-m", "p2data_cli.main", "build-pairs", "--dataset",
                        "scannet", "--root", str(tmp_path / "scans"), "--scene", scan.name,
                        "--split", "all", "--out", str(tmp_path / "out"), "-q"],
                       capture_output=True, text=True, timeout=300, cwd=REPO)
    assert r.returncode == 2
    lines = [line for line in r.stderr.splitlines() if "WARNING p2data" not in line]
    assert len(lines) == 1 and lines[0].startswith("error:"), r.stderr
    assert "depth/0.png: file is missing" in lines[0]


def test_a_pose_with_a_huge_number_is_one_line_without_numpy_warnings(real_copy):
    # found: a pose entry of 1e308 made R^T R overflow: numpy printed "RuntimeWarning:
    # overflow encountered in matmul" (two lines) before our error, whose det was printed
    # with 300 digits
    p = real_copy / "stairs/seq-02/frame-000001.pose.txt"
    words = p.read_text().split()
    words[2] = "1e308"
    p.write_text(" ".join(words) + "\n")
    lines = _refused_stairs(real_copy)
    assert len(lines) == 1 and "frame-000001.pose.txt: rotation is not orthonormal" in lines[0]
    assert len(lines[0]) < 400, lines[0]


def _listed(out: Path) -> set[str]:
    return {p.relative_to(out).as_posix()
            for p in build_manifest.shard_paths(out / "manifest.json")}


def test_a_build_with_another_partition_leaves_no_shard_in_no_manifest(synth_root,
                                                                       build_copy):
    # found by the soak: a build with another --frames-per-shard (or preset, or with
    # --overwrite) wrote its shards and entry and left the earlier build's files beside
    # them, listed by no manifest, where `--shards out/synth` read them too
    args = ["-q", "build-pairs", "--root", str(synth_root), "--scene", "synth", "--split",
            "all", "--out", str(build_copy), "--frames-per-shard", "5"]
    before = {p.name: p.read_bytes() for p in (build_copy / "synth").glob("*.h5")}
    r = CliRunner().invoke(main, args)
    _one_line(r, Path("seq-01.h5"))
    assert "would be listed in no manifest" in r.output and "--overwrite" in r.output
    assert {p.name: p.read_bytes() for p in (build_copy / "synth").glob("*.h5")} == before
    r = CliRunner().invoke(main, [*args, "--overwrite"])
    assert r.exit_code == 0, r.output
    on_disk = {f"synth/{p.name}" for p in (build_copy / "synth").glob("*.h5")}
    assert on_disk == _listed(build_copy) == {
        f"synth/seq-0{s}-part00{k}.h5" for s in (1, 2) for k in (0, 1)}


def test_a_stray_shard_in_the_scene_folder_is_named_not_kept_silently(synth_root,
                                                                      build_copy):
    # a complete shard the manifest does not list (a killed build's, a copy) is refused by
    # name; --overwrite removes it; a file that is no p2data shard is never touched
    shutil.copy(build_copy / "synth/seq-01.h5", build_copy / "synth/seq-09.h5")
    (build_copy / "synth/notes.h5").write_bytes(b"not a shard")
    args = ["-q", "build-pairs", "--root", str(synth_root), "--scene", "synth", "--split",
            "all", "--out", str(build_copy)]
    _one_line(CliRunner().invoke(main, args), Path("seq-09.h5"))
    r = CliRunner().invoke(main, [*args, "--overwrite"])
    assert r.exit_code == 0, r.output
    assert not (build_copy / "synth/seq-09.h5").exists()
    assert (build_copy / "synth/notes.h5").read_bytes() == b"not a shard"
    assert _listed(build_copy) == {"synth/seq-01.h5", "synth/seq-02.h5"}


def test_a_build_killed_while_writing_the_manifest_leaves_nothing_after_its_rerun(
        synth_root, build_copy):
    # found by the kills class (a 2-worker build killed at 4.86 s of 5.02): the re-run left
    # the killed run's temporary manifest beside manifest.json (only the scene folder's
    # temporary files were removed)
    stale = build_copy / ".manifest.json.4242-0badf00d.tmp"
    stale.write_text('{"format": "p2data-')
    other = build_copy / ".notes.txt.4242-0badf00d.tmp"  # not the manifest's: not ours
    other.write_text("x")
    shards = {p.name: p.read_bytes() for p in (build_copy / "synth").glob("*.h5")}
    r = CliRunner().invoke(main, ["-q", "build-pairs", "--root", str(synth_root), "--scene",
                                  "synth", "--split", "all", "--out", str(build_copy)])
    assert r.exit_code == 0, r.output
    assert not stale.exists() and other.exists()
    assert {p.name: p.read_bytes() for p in (build_copy / "synth").glob("*.h5")} == shards
    assert _listed(build_copy) == {"synth/seq-01.h5", "synth/seq-02.h5"}
