"""TUM RGB-D on real frames: is depth registered to colour, and what does undistortion move?

    python bench/tum_registration.py [--root tests/data/real_tum] [--scene NAME]

1. Registration. The benchmark states that depth is registered to colour. Check it on the
   frames: at depth discontinuities (> 10 cm between neighbours) the colour image should
   have its edges too. The mean colour gradient at the depth edges is measured with the
   depth edges shifted by (dv, du) in -20..20 px; a registered pair peaks near (0, 0). The
   ROS default intrinsics the benchmark mentions (cy 239.5 against freiburg1's 255.3) would
   put the peak about 16 px off.
2. Undistortion. How far the undistortion maps move pixels (freiburg1/2 are distorted).
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from p2data.datasets.tum import TumScene

R = 20


def edge_alignment(scene: TumScene) -> np.ndarray:
    """(2R+1, 2R+1) mean colour gradient at shifted depth edges, normalised to max 1."""
    score = np.zeros((2 * R + 1, 2 * R + 1))
    for i in scene.frame_indices(scene.scene):
        f = scene.read_frame(scene.scene, i)
        g = cv2.cvtColor(f.color, cv2.COLOR_RGB2GRAY).astype(np.float32)
        grad = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))
        d = f.depth_m
        jump_u = np.abs(np.diff(d, axis=1, prepend=d[:, :1])) > 0.1
        jump_v = np.abs(np.diff(d, axis=0, prepend=d[:1])) > 0.1
        edge = (jump_u | jump_v) & (d > 0)
        m = 40  # away from the black undistortion border
        edge[:m] = edge[-m:] = False
        edge[:, :m] = edge[:, -m:] = False
        v, u = np.nonzero(edge)
        for a in range(-R, R + 1):
            for b in range(-R, R + 1):
                score[a + R, b + R] += grad[v + a, u + b].mean()
    return score / score.max()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default="tests/data/real_tum")
    ap.add_argument("--scene", default="rgbd_dataset_freiburg1_xyz")
    args = ap.parse_args()
    scene = TumScene(args.root, args.scene)
    s = edge_alignment(scene)
    a, b = np.unravel_index(s.argmax(), s.shape)
    print(f"{args.scene}: {len(scene.frame_indices(scene.scene))} frames")
    print(f"colour gradient at depth edges: best shift (dv, du) = ({a - R}, {b - R}) px; "
          f"at (0, 0): {s[R, R]:.3f} of the best; best within +-2 px of (0, 0): "
          f"{s[R - 2:R + 3, R - 2:R + 3].max():.3f}; at dv = +-16 (ROS default cy): "
          f"{s[R + 16, R]:.3f} / {s[R - 16, R]:.3f}")
    print("shift        " + " ".join(f"{x:+5d}" for x in range(-R, R + 1, 4)))
    print("du (dv = 0)  " + " ".join(f"{x:5.3f}" for x in s[R, ::4]))
    print("dv (du = 0)  " + " ".join(f"{x:5.3f}" for x in s[::4, R]))
    seq = scene.seq
    if seq._maps is None:
        print("no distortion: nothing is resampled")
        return
    mx, my = seq._maps
    vv, uu = np.mgrid[0:seq.height, 0:seq.width]
    shift = np.hypot(mx - uu, my - vv)
    print(f"undistortion moves pixels by median {np.median(shift):.1f} px, 90th percentile "
          f"{np.percentile(shift, 90):.1f} px, max {shift.max():.1f} px (corners)")


if __name__ == "__main__":
    main()
