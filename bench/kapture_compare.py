"""Colour-camera poses of our kapture export beside another kapture of the same frames
(kapture's own 7-Scenes import, ``samples/7scenes/kapture/<scene>/both`` in
github.com/naver/kapture), both read with kapture's own reader::

    python bench/kapture_compare.py --ours EXPORT/stairs/mapping EXPORT/stairs/query \\
        --reference KAPTURE_REPO/samples/7scenes/kapture/stairs/both --sensor kinect_rgb

Images are matched by name without extension (kapture's sample re-encoded them as JPEG).
Prints, per image, the rotation angle and the translation between the two colour-camera
poses (camera-to-world), and their medians.
"""

from __future__ import annotations

import argparse

import numpy as np


def camera_poses(folder: str, sensor: str | None) -> dict[str, np.ndarray]:
    """Image name without extension -> (4, 4) camera-to-world of its camera."""
    import kapture
    import kapture.io.csv
    import quaternion

    kd = kapture.io.csv.kapture_from_dir(folder)
    traj = kapture.rigs_remove(kd.trajectories, kd.rigs) if kd.rigs else kd.trajectories
    out = {}
    for ts, cam, name in kapture.flatten(kd.records_camera):
        if sensor is not None and cam != sensor:
            continue
        pose = traj[ts, cam]
        T_cw = np.eye(4)
        T_cw[:3, :3] = quaternion.as_rotation_matrix(pose.r)
        T_cw[:3, 3] = pose.t.ravel()
        out[name.rsplit(".", 1)[0]] = np.linalg.inv(T_cw)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ours", nargs="+", required=True, help="kapture folders of our export")
    ap.add_argument("--reference", required=True, help="another kapture of the same frames")
    ap.add_argument("--sensor", default=None, help="the reference's colour camera id")
    args = ap.parse_args()
    ours: dict[str, np.ndarray] = {}
    for f in args.ours:
        ours |= camera_poses(f, "color")
    ref = camera_poses(args.reference, args.sensor)
    rot, trans = [], []
    for name in sorted(set(ours) & set(ref)):
        d = np.linalg.inv(ref[name]) @ ours[name]
        angle = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
        dist = np.linalg.norm(ours[name][:3, 3] - ref[name][:3, 3])
        rot.append(angle)
        trans.append(dist)
        print(f"{name:<32} {angle:.7f} deg {dist * 1e6:.4f} um")
    print(f"{len(rot)} images in both (ours {len(ours)}, reference {len(ref)}): median "
          f"{np.median(rot):.6f} deg (max {np.max(rot):.6f}), median "
          f"{np.median(trans) * 1e6:.4f} um (max {np.max(trans) * 1e6:.4f})")


if __name__ == "__main__":
    main()
