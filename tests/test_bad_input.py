"""Every kind of bad input gives one clear error naming the file, or a recorded skip."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from p2data.datasets.base import read_frames
from p2data.datasets.sevenscenes import open_scene
from p2data.errors import DatasetError

FRAME = "stairs/seq-02/frame-000001"


def read(root):
    return open_scene(root, "stairs").read_frame("seq-02", 1)


def expect_error(root, problem: str, path_part: str, text: str) -> DatasetError:
    with pytest.raises(DatasetError) as info:
        read(root)
    err = info.value
    assert err.problem == problem
    assert path_part in err.path and path_part in str(err)
    assert text in str(err)
    return err


def test_missing_pose_file(real_copy):
    (real_copy / f"{FRAME}.pose.txt").unlink()
    expect_error(real_copy, "missing_file", "frame-000001.pose.txt", "missing")


def test_missing_depth_file(real_copy):
    (real_copy / f"{FRAME}.depth.png").unlink()
    expect_error(real_copy, "missing_file", "frame-000001.depth.png", "restore it")


def test_truncated_png(real_copy):
    p = real_copy / f"{FRAME}.depth.png"
    p.write_bytes(p.read_bytes()[: 5000])
    expect_error(real_copy, "corrupt_png", "frame-000001.depth.png", "truncated")


def test_corrupt_png(real_copy):
    p = real_copy / f"{FRAME}.color.png"
    data = bytearray(p.read_bytes())
    data[100:400] = b"\x00" * 300  # destroy the image data, keep header and IEND
    p.write_bytes(bytes(data))
    expect_error(real_copy, "corrupt_png", "frame-000001.color.png", "fails its CRC")


def test_not_a_png(real_copy):
    (real_copy / f"{FRAME}.color.png").write_bytes(b"hello")
    expect_error(real_copy, "corrupt_png", "frame-000001.color.png", "not a PNG")


def test_wrong_image_size(real_copy):
    p = real_copy / f"{FRAME}.color.png"
    cv2.imwrite(str(p), cv2.resize(cv2.imread(str(p)), (320, 240)))
    expect_error(real_copy, "wrong_image_size", "frame-000001.color.png",
                 "320x240, expected 640x480")


def test_depth_saved_as_8_bit(real_copy):
    cv2.imwrite(str(real_copy / f"{FRAME}.depth.png"), np.full((480, 640), 9, np.uint8))
    expect_error(real_copy, "bad_depth_format", "frame-000001.depth.png", "16-bit")


def test_all_invalid_depth(real_copy):
    d = np.zeros((480, 640), np.uint16)
    d[:, ::2] = 65535
    cv2.imwrite(str(real_copy / f"{FRAME}.depth.png"), d)
    expect_error(real_copy, "all_invalid_depth", "frame-000001.depth.png", "no valid pixel")


def test_nan_pose(real_copy):
    p = real_copy / f"{FRAME}.pose.txt"
    vals = p.read_bytes().split()
    p.write_bytes(b"\t".join([b"nan"] + vals[1:]))
    expect_error(real_copy, "invalid_pose", "frame-000001.pose.txt", "non-finite")


def test_pose_far_from_rotation(real_copy):
    T = np.eye(4)
    T[:3, :3] *= 1.05  # a scaled matrix is not a rotation
    (real_copy / f"{FRAME}.pose.txt").write_text("\n".join(" ".join(map(str, r)) for r in T))
    err = expect_error(real_copy, "invalid_pose", "frame-000001.pose.txt", "not orthonormal")
    assert "limit 0.01" in str(err)


def test_pose_with_wrong_count(real_copy):
    (real_copy / f"{FRAME}.pose.txt").write_text("1 0 0\n0 1 0\n")
    expect_error(real_copy, "invalid_pose", "frame-000001.pose.txt", "6 numbers, expected 16")


def test_missing_split_file(real_copy):
    (real_copy / "stairs/TestSplit.txt").unlink()
    s = open_scene(real_copy, "stairs")
    assert s.split("train") == ["seq-02", "seq-03"]
    with pytest.raises(DatasetError, match=r"TestSplit.txt: split file is missing .*never guessed"):
        s.split("test")


def test_unknown_scene_name(real_root):
    with pytest.raises(DatasetError) as info:
        open_scene(real_root, "kitchen")
    msg = str(info.value)
    assert "unknown scene name 'kitchen'" in msg and "chess" in msg and "found: stairs" in msg
    assert "p2data synth" in msg


def test_known_scene_not_downloaded(real_root):
    with pytest.raises(DatasetError, match=r"no chess/ folder or chess.zip here"):
        open_scene(real_root, "chess")


def test_zip_that_is_not_a_zip(tmp_path):
    (tmp_path / "chess.zip").write_bytes(b"<html>404 not found</html>")
    with pytest.raises(DatasetError, match=r"chess.zip: is not a readable zip.*re-download"):
        open_scene(tmp_path, "chess")


def test_missing_root(tmp_path):
    with pytest.raises(DatasetError, match=r"dataset root does not exist.*p2data synth"):
        open_scene(tmp_path / "nowhere", "chess")


def test_bulk_read_skips_with_reasons(real_copy):
    (real_copy / f"{FRAME}.pose.txt").unlink()
    s = open_scene(real_copy, "stairs")
    frames, skipped = read_frames(s, "seq-02", [0, 1, 2], on_error="skip")
    assert [f.frame_index for f in frames] == [0, 2]
    assert len(skipped) == 1
    sk = skipped[0]
    assert (sk.scene, sk.sequence, sk.frame_index, sk.problem) == ("stairs", "seq-02", 1,
                                                                   "missing_file")
    assert sk.path.endswith("frame-000001.pose.txt") and "missing" in sk.reason
    with pytest.raises(DatasetError):
        read_frames(s, "seq-02", [0, 1, 2], on_error="fail")
    with pytest.raises(ValueError, match="on_error"):
        read_frames(s, "seq-02", [0], on_error="ignore")


@pytest.mark.parametrize("name, module, call", [
    ("P2DATA_KERNELS", "p2data.geometry.kernels", lambda m: m.enabled()),
    ("P2DATA_BUILD_UNITS", "p2data.stages.pairs.run", lambda m: m.by_chunks(1, 2)),
    ("P2DATA_WORKER_START", "p2data.stages.pairs.run", lambda m: m.process_pool(1)),
])
def test_an_environment_setting_is_checked_where_it_is_used(monkeypatch, name, module, call):
    import importlib

    from p2data.errors import InputError

    monkeypatch.setenv(name, "bogus")
    mod = importlib.import_module(module)  # importing never fails on it ...
    with pytest.raises(InputError, match=f"environment variable {name}='bogus': must be one "
                                         f"of"):
        call(mod)  # ... using it says which variable and what it takes
