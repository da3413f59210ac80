"""TUM RGB-D: list files, association, ground-truth interpolation, on the real frames
(tests/data/real_tum, 5 frames of freiburg1_xyz) and by hand."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from p2data.datasets.tum import (
    associate,
    interpolate_pose,
    parse_groundtruth,
    parse_list,
)
from p2data.errors import DatasetError
from p2data.geometry.transforms import quaternion_to_rotation, slerp

SEQ = Path(__file__).parent / "data/real_tum/rgbd_dataset_freiburg1_xyz"


def test_association_of_the_real_frames():
    rgb = parse_list((SEQ / "rgb.txt").read_bytes(), "rgb.txt")
    depth = parse_list((SEQ / "depth.txt").read_bytes(), "depth.txt")
    assert len(rgb.names) == 5 and rgb.names[0] == "rgb/1305031102.175304.png"
    pick = associate(rgb.timestamps, depth.timestamps)
    # Each colour frame's depth is the one listed beside it, 9-15 ms earlier.
    assert pick.tolist() == [0, 1, 2, 3, 4]
    dt = rgb.timestamps - depth.timestamps[pick]
    assert np.all((dt > 0.009) & (dt < 0.016))
    # 0.02 s is the limit: a colour frame 30 ms from any depth frame has none.
    assert associate(rgb.timestamps + 0.05, depth.timestamps).tolist() == [-1] * 5
    assert associate(rgb.timestamps, np.zeros(0)).tolist() == [-1] * 5


def test_pose_is_the_groundtruth_interpolated_at_the_colour_time():
    rgb = parse_list((SEQ / "rgb.txt").read_bytes(), "rgb.txt")
    gt = parse_groundtruth((SEQ / "groundtruth.txt").read_bytes(), "groundtruth.txt")
    assert len(gt.timestamps) == 600
    # Independently: scipy's Slerp and numpy's interp over the same two bracketing lines.
    rot = Rotation.from_quat(gt.quaternions)  # scipy's order is x y z w too
    for t in rgb.timestamps:
        T = interpolate_pose(gt, float(t))
        want_R = Slerp(gt.timestamps, rot)([t]).as_matrix()[0]
        want_t = [np.interp(t, gt.timestamps, gt.translations[:, k]) for k in range(3)]
        np.testing.assert_allclose(T[:3, :3], want_R, atol=1e-9)
        np.testing.assert_allclose(T[:3, 3], want_t, atol=1e-12)
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    # The first colour frame, by hand: 1305031102.175304 lies between the ground-truth
    # lines at ...102.1740 and ...102.1842 (checked in the file).
    i = np.searchsorted(gt.timestamps, rgb.timestamps[0])
    assert gt.timestamps[i - 1] <= rgb.timestamps[0] <= gt.timestamps[i]
    assert interpolate_pose(gt, gt.timestamps[0] - 0.01) is None
    assert interpolate_pose(gt, gt.timestamps[-1] + 0.01) is None


def test_quaternion_and_slerp_by_hand():
    np.testing.assert_allclose(quaternion_to_rotation([0, 0, 0, 1]), np.eye(3))
    Rz = quaternion_to_rotation([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])  # 90 deg
    np.testing.assert_allclose(Rz, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    half = slerp([0, 0, 0, 1], [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)], 0.5)
    np.testing.assert_allclose(half, [0, 0, np.sin(np.pi / 8), np.cos(np.pi / 8)], atol=1e-12)
    # -q is the same rotation: slerp takes the short way.
    np.testing.assert_allclose(slerp([0, 0, 0, 1], [0, 0, 0, -1], 0.3), [0, 0, 0, 1])
    with pytest.raises(ValueError, match="zero quaternion"):
        quaternion_to_rotation([0, 0, 0, 0])


@pytest.mark.parametrize("text, match", [
    (b"1.0 rgb/a.png extra\n", "3 fields"),
    (b"x rgb/a.png\n", "not a time"),
    (b"2.0 rgb/a.png\n1.0 rgb/b.png\n", "strictly increasing"),
])
def test_bad_list_files_name_the_file(text, match):
    with pytest.raises(DatasetError, match=f"rgb.txt: .*{match}"):
        parse_list(text, "rgb.txt")


def test_bad_groundtruth_names_the_file():
    with pytest.raises(DatasetError, match="groundtruth.txt: line 2 is not 8 finite"):
        parse_groundtruth(b"# c\n1 0 0 0 0 0 0 nan\n", "groundtruth.txt")
    with pytest.raises(DatasetError, match="at least 2"):
        parse_groundtruth(b"1 0 0 0 0 0 0 1\n", "groundtruth.txt")


def test_freiburg1_camera_and_what_undistortion_moves():
    import json

    import cv2

    from p2data.datasets.tum import camera_of, undistortion_maps

    cams = json.loads((Path(__file__).parents[1] / "data_manifests/tum.json").read_text())[
        "cameras"]
    K, dist = camera_of("rgbd_dataset_freiburg1_xyz", cams, "x")
    assert K[0, 0] == 517.3 and K[1, 2] == 255.3 and dist[0] == 0.2624
    assert not np.any(camera_of("rgbd_dataset_freiburg3_long_office", cams, "x")[1])
    assert undistortion_maps(*camera_of("rgbd_dataset_freiburg3_x", cams, "x"), 640, 480) is None
    with pytest.raises(DatasetError, match="does not say its camera"):
        camera_of("my_capture", cams, "x")
    m1, m2 = undistortion_maps(K, dist, 640, 480)
    # Independently: distort the undistorted pixel grid with the model (projectPoints) and
    # compare with the maps.
    vv, uu = np.mgrid[0:480:40, 0:640:40].astype(np.float64)
    rays = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1)
    proj, _ = cv2.projectPoints(rays.reshape(-1, 3), np.zeros(3), np.zeros(3), K, dist)
    got = np.stack([m1[::40, ::40], m2[::40, ::40]], -1).reshape(-1, 2)
    np.testing.assert_allclose(got, proj.reshape(-1, 2), atol=1e-2)
    shift = np.hypot(m1 - np.arange(640)[None], m2 - np.arange(480)[:, None])
    # freiburg1's distortion moves the centre by < 1 px and the corners by several pixels.
    assert shift[200:280, 280:360].max() < 1.0 and shift[0, 0] > 5.0


def test_sequence_reader_on_the_real_frames(tmp_path):
    import shutil

    from p2data.datasets.tum import TumSequence

    seq = TumSequence(SEQ)
    assert len(seq) == 5 and seq.image_name(0) == "rgb/1305031102.175304.png"
    color, depth, cbytes, dbytes = seq.read_images(2)
    assert color.shape == (480, 640, 3) and color.dtype == np.uint8
    assert depth.dtype == np.float32 and 0.3 < np.median(depth[depth > 0]) < 3.0
    assert (depth == 0).mean() < 0.5 and len(cbytes) > 100_000 and len(dbytes) > 50_000
    np.testing.assert_allclose(seq.pose(2)[:3, 3], interpolate_pose(seq.groundtruth,
                                                                    seq.timestamp(2))[:3, 3])
    # Bad inputs: each a DatasetError naming the file, with what happened.
    bad = tmp_path / "rgbd_dataset_freiburg1_xyz"
    shutil.copytree(SEQ, bad)
    lines = (bad / "depth.txt").read_text().splitlines()
    (bad / "depth.txt").write_text("\n".join(lines[:4] + lines[5:]) + "\n")  # drop depth 1
    gt = (bad / "groundtruth.txt").read_text().splitlines()
    (bad / "groundtruth.txt").write_text("\n".join(gt[:3] + gt[200:]) + "\n")  # starts later
    s = TumSequence(bad)
    with pytest.raises(DatasetError, match=r"depth.txt: no depth frame within 0.02 s of "
                                           r"rgb/1305031103"):
        s.read_images(1)
    with pytest.raises(DatasetError, match="groundtruth.txt: frame rgb/1305031102.175304.png "
                                           ".* is outside the ground truth"):
        s.pose(0)
    (bad / "rgb.txt").unlink()
    with pytest.raises(DatasetError, match="not a TUM RGB-D sequence: rgb.txt missing"):
        TumSequence(bad)
