"""How our labels compare with what a peer's own loader computes on our export.

``bench/peer_loaders.py`` runs the peer's loader (in the peer's environment) and saves what
it produced; this script (in ours) puts it beside the shards the export came from::

    python bench/export_agreement.py vision3d --shards PAIRS/manifest.json --loader v3d.npz
    python bench/export_agreement.py p2net --shards PAIRS/manifest.json --loader p2n.npz

- ``vision3d`` (2D3D-MATR): the loader finds correspondences itself (mutual nearest
  neighbours of its back-projected depth and the moved cloud, within 3.75 cm and 8 px).
  Printed per item and overall: the share of our labels (rounded to whole pixels) that are
  among its matches, the share of its matches that are among our labels, and the 3D
  residuals |back-projected pixel - moved point| of both sets in the loader's own geometry.
- ``p2net`` (official P2-Net): every label the loader sampled must be one of ours
  (point index and rounded pixel); printed: how many were checked, how many matched.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from p2data.export.base import ExportInputs
from p2data.export.matr import _cloud_name, _names
from p2data.export.p2net_release import round_labels, scene_folder


def _items(npz) -> dict[str, list]:
    out: dict[str, list] = defaultdict(list)
    keys = sorted((k for k in npz.files if "/" in k), key=lambda k: int(k.rsplit("/", 1)[1]))
    for k in keys:
        out[k.rsplit("/", 1)[0]].append(npz[k])
    for k in npz.files:
        if "/" not in k:
            out[k] = list(npz[k])
    return out


def vision3d(inputs: ExportInputs, loader: dict) -> None:
    by_name = {}
    for p in inputs.pairs:
        ext = "png" if inputs.readers[p.shard].image_bytes(p.index)[:4] == b"\x89PNG" else "jpg"
        by_name[(_names(p, ext)[0], _cloud_name(p))] = p
    ours_in, theirs_in, res_ours, res_theirs, stored = [], [], [], [], []
    same_point, px_gap, to_surface = [], [], []
    n_ours = n_theirs = 0
    print(f"{'image':<40} {'cloud':<44} {'ours':>7} {'loader':>7} {'ours in':>8} "
          f"{'its in':>7} {'med mm':>7}")
    for i, (img, cloud) in enumerate(zip(loader["image_file"], loader["cloud_file"],
                                         strict=True)):
        p = by_name[(str(img), str(cloud))]
        pixel, point, residual = inputs.readers[p.shard].labels(p.index)
        stored.append(np.abs(residual))
        rc = np.rint(pixel[:, ::-1]).astype(np.int64)
        w = int(loader["image_hw"][i][1])
        ours = set((rc[:, 0] * w + rc[:, 1]) * (1 << 32) + point.astype(np.int64))
        pix, idx = loader["pixels"][i].astype(np.int64), loader["indices"][i]
        theirs = set((pix[:, 0] * w + pix[:, 1]) * (1 << 32) + idx)
        common = len(ours & theirs)
        pm, cam = loader["point_map"][i], loader["cloud_in_camera"][i]
        r_o = np.linalg.norm(pm[rc[:, 0], rc[:, 1]] - cam[point], axis=1)
        r_t = np.linalg.norm(pm[pix[:, 0], pix[:, 1]] - cam[idx], axis=1)
        # The same point matched by both, and how far apart its two pixels are.
        where = dict(zip(idx.tolist(), pix.tolist(), strict=True))
        both = np.array([q in where for q in point.tolist()], bool)
        same_point.append(both.mean() if len(both) else 0.0)
        if both.any():
            theirs_px = np.array([where[q] for q in point[both].tolist()], np.float64)
            px_gap.append(np.linalg.norm(theirs_px - pixel[both][:, ::-1], axis=1))
        # Our labelled points' distance to the nearest back-projected pixel (the surface
        # the loader sees), the measure its own matches are held to.
        valid = pm[..., 2] > 0
        tree = cKDTree(pm[valid].astype(np.float64))
        to_surface.append(tree.query(cam[point].astype(np.float64))[0])
        ours_in.append(common / max(len(ours), 1))
        theirs_in.append(common / max(len(theirs), 1))
        res_ours.append(r_o)
        res_theirs.append(r_t)
        n_ours += len(ours)
        n_theirs += len(theirs)
        print(f"{img:<40} {cloud:<44} {len(ours):>7} {len(theirs):>7} {ours_in[-1]:>8.3f} "
              f"{theirs_in[-1]:>7.3f} {np.median(r_t) * 1000:>7.2f}")
    ro, rt = np.concatenate(res_ours) * 1000, np.concatenate(res_theirs) * 1000
    print(f"\n{len(ours_in)} pairs: {n_ours} of our labels, {n_theirs} loader matches")
    gap = np.concatenate(px_gap)
    print(f"our labelled points that the loader matches too: mean {np.mean(same_point):.3f} "
          f"per pair (min {np.min(same_point):.3f}); their pixels are a median "
          f"{np.median(gap):.2f} px apart (90th {np.percentile(gap, 90):.2f}, within 1.5 px "
          f"{np.mean(gap <= 1.5):.3f})")
    print(f"our labels among the loader's matches (same point and whole pixel): mean "
          f"{np.mean(ours_in):.3f} per pair (min {np.min(ours_in):.3f})")
    print(f"loader matches among our labels:      mean {np.mean(theirs_in):.3f} per pair "
          f"(min {np.min(theirs_in):.3f})")
    st = np.concatenate(stored) * 1000
    q = np.percentile(st, [50, 90, 99])
    print(f"stored |depth residual| of our labels             median {q[0]:.2f} mm, 90th "
          f"{q[1]:.2f} mm, 99th {q[2]:.2f} mm")
    sf = np.concatenate(to_surface) * 1000
    q = np.percentile(sf, [50, 90, 99])
    print(f"our labelled points to the nearest back-projected pixel: median {q[0]:.2f} mm, "
          f"90th {q[1]:.2f} mm, 99th {q[2]:.2f} mm, within 1 cm {np.mean(sf < 10):.4f}")
    for name, r in (("our labels", ro), ("loader matches", rt)):
        q = np.percentile(r, [50, 90, 99])
        print(f"3D residual, loader geometry, {name:<15} median {q[0]:.2f} mm, 90th "
              f"{q[1]:.2f} mm, 99th {q[2]:.2f} mm, within 1 cm {np.mean(r < 10):.4f}")


def p2net(inputs: ExportInputs, loader: dict) -> None:
    by_key = {}
    for p in inputs.pairs:
        if p.own:
            key = f"{scene_folder(p)}/{p.sequence}/ptcld_{p.frame}.pkl"
            by_key[key] = p
    checked = matched = 0
    for i, pid in enumerate(loader["pair_id"]):
        p = by_key[str(pid)]
        pixel, point, _ = inputs.readers[p.shard].labels(p.index)
        rows, _, _ = round_labels(pixel, point)
        ours = {(int(a), int(b), int(c)) for a, b, c in rows}
        idx, pix = loader["indices"][i], np.rint(loader["pixels"][i]).astype(np.int64)
        got = [(int(a), int(b), int(c)) for a, (b, c) in zip(idx, pix, strict=True)]
        checked += len(got)
        matched += sum(g in ours for g in got)
        assert loader["points"][i] == p.fragment.points, (pid, loader["points"][i])
    print(f"{len(loader['pair_id'])} items: {matched} of {checked} sampled labels are ours "
          f"(point index and rounded pixel); fragment sizes equal")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("peer", choices=["vision3d", "p2net"])
    ap.add_argument("--shards", nargs="+", required=True)
    ap.add_argument("--loader", type=Path, required=True, help="npz of bench/peer_loaders.py")
    args = ap.parse_args()
    inputs = ExportInputs.read(args.shards)
    loader = _items(np.load(args.loader))
    try:
        (vision3d if args.peer == "vision3d" else p2net)(inputs, loader)
    finally:
        inputs.close()


if __name__ == "__main__":
    main()
