"""Is a real sequence what its files say? Three checks of any source p2data reads, each
beside a control that must fail it:

1. **Colour and depth registered.** At depth discontinuities (> 10 cm between neighbours)
   the colour image should have its edges too: the mean colour gradient at the depth edges
   of the depth registered into the colour camera, shifted by (dv, du) in -20..20 px, peaks
   near (0, 0) for registered cameras (bench/tum_registration.py's test, for every source).
2. **Poses agree with depth.** Frame i's depth, moved by the poses into frame i + gap's
   colour camera, against frame i + gap's own depth: the median |z difference| where both
   are valid. Control: the same with frame i's pose used for both frames (no motion),
   which a good trajectory must beat by a wide margin.
3. **Labels.** The stored depth residuals of a build's correspondences (point z in the
   colour camera minus the registered depth at its pixel): their median and 90th
   percentile (``--shards``).

    python bench/source_check.py --dataset tum --root DATA/tum \\
        --scene rgbd_dataset_freiburg1_rpy [--gap 5] [--every 10] [--shards S.h5 ...]
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from p2data import schema
from p2data.datasets.registry import open_scene
from p2data.geometry.transforms import invert_rigid, transform_points

R = 20


def edge_alignment(frames) -> np.ndarray:
    """(2R+1, 2R+1) mean colour gradient at the shifted depth edges of the frames (depth in
    the colour camera), normalised to max 1."""
    score = np.zeros((2 * R + 1, 2 * R + 1))
    for f in frames:
        g = cv2.cvtColor(f.color, cv2.COLOR_RGB2GRAY).astype(np.float32)
        grad = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))
        d = f.depth_color_m
        edge = ((np.abs(np.diff(d, axis=1, prepend=d[:, :1])) > 0.1)
                | (np.abs(np.diff(d, axis=0, prepend=d[:1])) > 0.1)) & (d > 0)
        m = 40  # away from the image border (and an undistortion's black frame)
        edge[:m] = edge[-m:] = False
        edge[:, :m] = edge[:, -m:] = False
        v, u = np.nonzero(edge)
        if not len(v):
            continue
        for a in range(-R, R + 1):
            for b in range(-R, R + 1):
                score[a + R, b + R] += grad[v + a, u + b].mean()
    return score / max(score.max(), 1e-12)


def depth_agreement(a, b, T_b_a: np.ndarray) -> np.ndarray:
    """|z| differences (m) of frame a's registered depth moved by T_b_a into frame b's colour
    camera, against b's registered depth, where both are valid."""
    d = a.depth_color_m
    v, u = np.nonzero(d > 0)
    K = a.K_color
    z = d[v, u].astype(np.float64)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    p = transform_points(T_b_a, cam)
    Kb = b.K_color
    front = p[:, 2] > 0.1
    p = p[front]
    ub = np.floor(Kb[0, 0] * p[:, 0] / p[:, 2] + Kb[0, 2] + 0.5).astype(np.int64)
    vb = np.floor(Kb[1, 1] * p[:, 1] / p[:, 2] + Kb[1, 2] + 0.5).astype(np.int64)
    db = b.depth_color_m
    inside = (ub >= 0) & (ub < db.shape[1]) & (vb >= 0) & (vb < db.shape[0])
    zb = db[vb[inside], ub[inside]]
    ok = zb > 0
    return np.abs(p[inside][ok, 2] - zb[ok])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--root", required=True)
    ap.add_argument("--scene", required=True)
    ap.add_argument("--gap", type=int, default=5, help="frames between the two of a pair")
    ap.add_argument("--every", type=int, default=10, help="use every N-th frame")
    ap.add_argument("--shards", nargs="*", default=[], help="a build of the scene")
    args = ap.parse_args()
    scene = open_scene(args.dataset, args.root, args.scene)
    for seq in scene.split("all"):
        idx = scene.frame_indices(seq)
        use = idx[::args.every]
        frames = [scene.read_frame(seq, i) for i in use]
        s = edge_alignment(frames)
        a, b = np.unravel_index(s.argmax(), s.shape)
        print(f"{args.scene}/{seq}: {len(idx)} frames, {len(use)} checked")
        print(f"  1. colour gradient at depth edges: best shift (dv, du) = ({a - R}, {b - R}) "
              f"px; at (0, 0) {s[R, R]:.3f} of the best; at (+-8, 0) "
              f"{s[R + 8, R]:.3f} / {s[R - 8, R]:.3f}")
        moved, still = [], []
        for i in use:
            j = idx.index(i) + args.gap
            if j >= len(idx):
                break
            fa, fb = scene.read_frame(seq, i), scene.read_frame(seq, idx[j])
            moved.append(np.median(depth_agreement(
                fa, fb, invert_rigid(fb.T_world_color) @ fa.T_world_color)))
            still.append(np.median(depth_agreement(fa, fb, np.eye(4))))
        if moved:
            print(f"  2. depth of frame i in frame i+{args.gap} by the poses: median |dz| "
                  f"{np.median(moved) * 1000:.1f} mm (90th percentile over pairs "
                  f"{np.percentile(moved, 90) * 1000:.1f}); without the motion (control) "
                  f"{np.median(still) * 1000:.1f} mm; {len(moved)} pairs")
    if args.shards:
        res = []
        for p in schema.resolve_shards(args.shards):
            with schema.ShardReader(p) as r:
                res.append(np.asarray(r.depth_residuals(), np.float64))
        res = np.abs(np.concatenate(res))
        print(f"  3. labels: {len(res)} correspondences, |depth residual| median "
              f"{np.median(res) * 1000:.1f} mm, 90th percentile "
              f"{np.percentile(res, 90) * 1000:.1f} mm")


if __name__ == "__main__":
    main()
