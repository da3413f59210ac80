"""The KPConv point branch and its input pyramid against the official P2-Net code
(BingCS/P2-Net), run side by side on the same clouds (the workspace's official-parity judge,
judges/official_parity.py outside this repository, compares the other pieces; the point
branch needs the official C++ extension).

    python bench/official_point_branch.py --official-git P2NET_CLONE --official-ext DIR
        [--width 128] [--shard SHARD.h5 ...] [--json OUT]

``--official-git``: a clone (bare or not) of BingCS/P2-Net; its networks/ data/ options/
utils/ are extracted (``git archive``) into a scratch folder and imported as they are.
``--official-ext``: a folder holding the official ``cpp_wrappers`` package with its two
extensions (grid_subsampling, radius_neighbors) built by you for this Python from that
repository's cpp_wrappers/ sources (this script builds nothing). matplotlib and the official
utils.base_tools (open3d) are stubbed when they do not import, as the parity judge does.

Compared, each with its max relative difference or its set agreement:
  1. pyramid: the official ``batch_grid_subsampling`` (``random_grid_orient=False``) against
     ours (p2net.model.pyramid.build_pyramid) level by level (the same points, matched by
     position); the official ``batch_neighbors`` cropped to its neighbour limits
     (PointCloudDataset.neighborhood_limits, 51, 42, 35, 31, 30) against ours at the same
     limits, for the convolution, pooling and upsampling lists (the same neighbours, nearest
     first). The official ``descriptor_inputs`` rotates the subsampling grid at random per
     item (``random_grid_orient=True``): printed for the record (ours is axis-aligned).
  2. network: the official KPFCNN (options/opt_p2net.py's architecture, ``use_batch_norm``
     False as options/opt_base.py sets it) and ours (``ModelConfig(point_layout="official",
     norm="none")``) with the official weights and kernel points copied into ours, on the
     official pyramid: the output features and the gradients of a fixed random projection
     of them with respect to every weight.

Exit 0 when every compared piece agrees (1e-5 relative; identical sets), 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import types
from pathlib import Path
from types import SimpleNamespace

import numpy as np

TOL = 1e-5
OFFICIAL_LIMITS = (51, 42, 35, 31, 30)
ROWS: list[dict] = []


def row(name: str, value, ok: bool, note: str = "", decides: bool = True) -> bool:
    """One comparison; ``decides``: it counts for the exit code (else printed for the
    record, with [info])."""
    ROWS.append({"name": name, "value": value, "verdict": "agree" if ok else "DIFFER",
                 "decides": decides, "note": note})
    print(f"{name} | {value} | {'agree' if ok else 'DIFFER'}" + ("" if decides else " [info]")
          + (f" | {note}" if note else ""), flush=True)
    return ok or not decides


def load_official(git_dir: str, ext_dir: str, work: str) -> SimpleNamespace:
    dest = os.path.join(work, "official-p2net")
    os.makedirs(dest, exist_ok=True)
    subprocess.run(f"git -C {shlex.quote(git_dir)} archive HEAD networks data options utils "
                   f"| tar -x -C {shlex.quote(dest)}", shell=True, check=True)
    head = subprocess.check_output(["git", "-C", git_dir, "rev-parse", "HEAD"], text=True)
    for name in ("matplotlib", "matplotlib.pyplot"):
        try:
            __import__(name)
        except ImportError:
            sys.modules[name] = types.ModuleType(name)
    sys.path[:0] = [dest, os.path.abspath(ext_dir)]
    try:
        import utils.base_tools  # noqa: F401
    except ImportError:
        sys.modules["utils.base_tools"] = types.ModuleType("utils.base_tools")
    import importlib
    ref = SimpleNamespace(head=head.strip()[:7], dest=dest)
    ref.common = importlib.import_module("data.common")
    ref.d3f = importlib.import_module("networks.d3f")
    o = importlib.import_module("options.opt_p2net").Options()
    o.initialize()
    ref.opt = o.parser.parse_args([])
    ref.opt.use_batch_norm, ref.opt.modulated, ref.opt.isTrain = False, False, True
    return ref


def surface(n_side: int, step: float, seed: int) -> np.ndarray:
    """A wavy surface sampled on a jittered grid, (n_side^2, 3) float32."""
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.arange(n_side), np.arange(n_side))
    xy = np.stack([gx.ravel(), gy.ravel()], 1) * step + rng.uniform(-step / 4, step / 4,
                                                                     (n_side ** 2, 2))
    z = 0.05 * np.sin(xy[:, 0] * 9) * np.cos(xy[:, 1] * 7)
    return np.concatenate([xy, z[:, None]], 1).astype(np.float32)


def official_pyramid(ref, pts: np.ndarray) -> dict:
    """The official descriptor_inputs' lists for one cloud, with an axis-aligned grid."""
    c = ref.common
    lengths = np.array([len(pts)], np.int32)
    r = ref.opt.first_subsampling_dl * ref.opt.conv_radius
    out = {"points": [], "neighbors": [], "pools": [], "upsamples": []}
    p = pts
    for lvl in range(5):
        conv = c.batch_neighbors(p, p, lengths, lengths, r)[:, :OFFICIAL_LIMITS[lvl]]
        out["points"].append(p)
        out["neighbors"].append(conv.astype(np.int64))
        if lvl == 4:
            break
        dl = 2 * r / ref.opt.conv_radius
        pool_p, pool_b = c.batch_grid_subsampling(p, lengths, sampleDl=dl,
                                                  random_grid_orient=False)
        pool = c.batch_neighbors(pool_p, p, pool_b, lengths, r)[:, :OFFICIAL_LIMITS[lvl]]
        up = c.batch_neighbors(p, pool_p, lengths, pool_b, 2 * r)[:, :OFFICIAL_LIMITS[lvl + 1]]
        out["pools"].append(pool.astype(np.int64))
        out["upsamples"].append(up.astype(np.int64))
        p, lengths, r = pool_p, pool_b, 2 * r
    return out


def _cells_apart(pts: np.ndarray, dl: float) -> int:
    """Points whose grid cell differs between grid_subsampling.cpp's float32 arithmetic,
    floor((p - floor(min / dl) dl) / dl), and ours, floor(p / dl) in float64 (relative to
    the same origin)."""
    p32, d32 = pts.astype(np.float32), np.float32(dl)
    origin = np.floor(p32.min(0) * (np.float32(1) / d32)) * d32
    theirs = np.floor((p32 - origin) / d32).astype(np.int64)
    ours = np.floor(pts.astype(np.float64) / dl).astype(np.int64)
    ours -= np.floor(origin.astype(np.float64) / dl + 0.5).astype(np.int64)
    return int((theirs != ours).any(1).sum())


def compare_pyramid(ref, pts: np.ndarray, label: str) -> bool:
    from scipy.spatial import cKDTree

    from p2net.model.pyramid import PyramidConfig, build_pyramid

    off = official_pyramid(ref, pts)
    ours = build_pyramid(pts, PyramidConfig(5, ref.opt.first_subsampling_dl, ref.opt.conv_radius,
                                            OFFICIAL_LIMITS))
    ok, maps = True, []
    for lvl in range(5):
        a, b = off["points"][lvl], ours["points"][lvl]
        if len(a) != len(b):
            moved = _cells_apart(off["points"][lvl - 1], 2 * ref.opt.first_subsampling_dl * 2 ** (
                lvl - 1))
            row(f"pyramid[{label}].points level {lvl}", f"{len(a)} vs {len(b)} points", False,
                f"{moved} of level {lvl - 1}'s {len(off['points'][lvl - 1])} points fall in "
                f"another cell by the official float32 arithmetic than by ours (float64): "
                f"points on a cell boundary, where the depth maps' 1 mm steps put many; the "
                f"later levels follow from these (not compared)")
            return ok
        d, j = cKDTree(b).query(a)  # official point i is our point j[i]
        bij = len(np.unique(j)) == len(j)
        rel = float(d.max() / max(np.abs(a).max(), 1e-30))
        ok &= row(f"pyramid[{label}].points level {lvl}", f"{len(a)} points, max rel {rel:.2g}",
                  bij and rel <= TOL, "official order: unordered_map; ours: voxel order")
        maps.append(j)
    for key, q_of, s_of in (("neighbors", lambda lv: lv, lambda lv: lv),
                            ("pools", lambda lv: lv + 1, lambda lv: lv),
                            ("upsamples", lambda lv: lv, lambda lv: lv + 1)):
        for lvl in range(len(off[key])):
            qi, si = maps[q_of(lvl)], maps[s_of(lvl)]
            n_s = len(si)
            to_ours = np.append(si, n_s)  # the shadow index maps to the shadow index
            A = to_ours[off[key][lvl]]  # official lists in our indices, by official query
            B = ours[key][lvl][qi]
            if key == "upsamples":  # ours keeps the nearest only (the network reads column 0)
                A = A[:, :1]
            width = max(A.shape[1], B.shape[1])
            A, B = (np.pad(x, ((0, 0), (0, width - x.shape[1])), constant_values=n_s)
                    for x in (A, B))
            same_sets = np.array([set(x) == set(y) for x, y in zip(A, B, strict=True)])
            same_order = (A == B).all(1)
            # where the orders differ, how far apart the swapped neighbours' distances are
            q = ours["points"][q_of(lvl)][qi].astype(np.float64)
            s_pts = np.vstack([ours["points"][s_of(lvl)], np.full((1, 3), np.nan)])
            gap = 0.0
            for i in np.nonzero(~same_order)[0]:
                da = np.linalg.norm(s_pts[A[i]] - q[i], axis=1)
                db = np.linalg.norm(s_pts[B[i]] - q[i], axis=1)
                gap = max(gap, float(np.nanmax(np.abs(da - db), initial=0.0)))
            ok &= row(f"pyramid[{label}].{key} level {lvl}",
                      f"{same_sets.mean():.4f} of lists the same set, {same_order.mean():.4f} in "
                      f"the same order", bool(same_sets.all()),
                      f"where the order differs, the swapped distances differ by <= "
                      f"{gap * 1e6:.2f} um (float32 against float64 distances)")
    # the official grid is rotated at random per item (descriptor_inputs' default)
    lengths = np.array([len(pts)], np.int32)
    rot, _ = ref.common.batch_grid_subsampling(pts, lengths,
                                               sampleDl=2 * ref.opt.first_subsampling_dl)
    print(f"# pyramid[{label}]: with the official default random_grid_orient=True level 1 has "
          f"{len(rot)} points (axis-aligned: {len(off['points'][1])}); ours is axis-aligned")
    return ok


def weight_pairs(official, ours) -> list[tuple]:
    """(official parameter, ours) for every weight, block by block: the official KPFCNN's
    encoder_blocks and decoder_blocks against our PointBranch (layout official, norm
    none)."""
    import torch

    enc, mine = list(official.encoder_blocks), ours._encoder()
    assert len(enc) == len(mine), (len(enc), len(mine))
    pairs = []
    for a, b in zip(enc, mine, strict=True):
        pairs.append((a.KPConv.weights, b.conv.weights))
        if hasattr(a, "unary1"):  # a resnet bottleneck
            if not isinstance(a.unary1, torch.nn.Identity):
                pairs += [(a.unary1.mlp.weight, b.unary1.lin.weight),
                          (a.unary1.batch_norm.bias, b.unary1.norm.bias)]
            pairs += [(a.batch_norm_conv.bias, b.norm.bias), (a.unary2.mlp.weight, b.unary2.weight),
                      (a.unary2.batch_norm.bias, b.norm2.bias)]
            if not isinstance(a.unary_shortcut, torch.nn.Identity):
                pairs += [(a.unary_shortcut.mlp.weight, b.shortcut.weight),
                          (a.unary_shortcut.batch_norm.bias, b.norm_sc.bias)]
        else:  # the simple block
            pairs.append((a.batch_norm.bias, b.norm.bias))
    unaries = [m for m in official.decoder_blocks if hasattr(m, "batch_norm")]
    assert len(unaries) == len(ours.dec)
    for a, b in zip(unaries, ours.dec, strict=True):
        pairs += [(a.mlp.weight, b.lin.weight), (a.batch_norm.bias, b.norm.bias)]
    pairs.append((official.decoder_blocks[-1].mlp.weight, ours.head.weight))
    return pairs


def compare_network(ref, pts: np.ndarray, width: int, label: str) -> bool:
    import torch

    from p2net.model.kpconv import PointBranch

    opt = SimpleNamespace(**vars(ref.opt))
    opt.first_features_dim = width
    cwd = os.getcwd()
    os.chdir(ref.dest)  # load_kernels writes its dispositions under networks/libs/kernels
    try:
        # The official code draws its kernel dispositions from numpy's global generator;
        # they are copied into ours below, so the comparison does not depend on the draw.
        torch.manual_seed(0)
        official = ref.d3f.KPFCNN(opt)
    finally:
        os.chdir(cwd)
    ours = PointBranch(width, 128, 5, opt.first_subsampling_dl, opt.conv_radius, opt.KP_extent,
                       1, norm="none", layout="official")
    n_off = sum(p.numel() for p in official.parameters() if p.requires_grad)
    n_ours = sum(p.numel() for p in ours.parameters())
    ok = row(f"network[{label}].parameters (width {width})", f"{n_off} vs {n_ours}",
             n_off == n_ours, "official trainable parameters (kernel points are fixed)")
    pairs = weight_pairs(official, ours)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for a, b in pairs:
            if a.ndim == 1:  # random biases: zeros would hide one applied in the wrong place
                a.copy_(0.1 * torch.randn(a.shape, generator=g))
            b.copy_(a)
        convs = [blk.KPConv for blk in official.encoder_blocks]
        for a, b in zip(convs, ours.convolutions(), strict=True):
            b.kernel_points.copy_(a.kernel_points)
    ok &= row(f"network[{label}].weights paired", f"{len(pairs)} tensors",
              len(pairs) == len(list(ours.parameters())) == sum(
                  p.requires_grad for p in official.parameters()))
    pyr = official_pyramid(ref, pts)
    t = [torch.from_numpy(np.ascontiguousarray(x)) for x in pyr["points"]]
    batch_off = SimpleNamespace(
        points=t, neighbors=[torch.from_numpy(x) for x in pyr["neighbors"]],
        pools=[torch.from_numpy(x) for x in pyr["pools"]],
        upsamples=[torch.from_numpy(x) for x in pyr["upsamples"]],
        features=torch.ones(len(pts), 1), stack_lengths=torch.tensor([len(pts)]),
        anc_keypts_inds=[torch.arange(len(pts))], backup_points=t[0])
    batch_ours = {"points": t, "neighbors": batch_off.neighbors, "pools": batch_off.pools,
                  "upsamples": batch_off.upsamples}
    f_off = official(batch_off, opt)[0][0].t()  # raw features (N, 128): valid_feat
    f_ours = ours(batch_ours)
    scale = float(f_off.detach().abs().max())
    d = float((f_off - f_ours).detach().abs().max()) / max(scale, 1e-30)
    ok &= row(f"network[{label}].forward (copied weights and kernel points)",
              f"max rel {d:.3g} (max |f| {scale:.4g})", d <= TOL)
    proj = torch.randn(f_off.shape, generator=g)
    ga = torch.autograd.grad((f_off * proj).sum(), [a for a, _ in pairs])
    gb = torch.autograd.grad((f_ours * proj).sum(), [b for _, b in pairs])
    rels = [float((x - y).abs().max()) / max(float(x.abs().max()), 1e-30)
            for x, y in zip(ga, gb, strict=True)]
    worst = int(np.argmax(rels))
    ok &= row(f"network[{label}].gradients in float32 (every weight)",
              f"max rel {rels[worst]:.3g} (tensor {worst} of {len(rels)}, "
              f"{tuple(ga[worst].shape)})", rels[worst] <= TOL,
              "float32 summation order (the float64 row below decides)", decides=False)
    # The same in float64 on both sides: what is left is a difference of computation, not
    # of float32 summation order.
    official.double()
    ours.double()
    b64 = {k: [x.double() if x.is_floating_point() else x for x in v]
           for k, v in batch_ours.items()}
    batch_off.points, batch_off.features = b64["points"], batch_off.features.double()
    batch_off.backup_points = b64["points"][0]
    f64_off = official(batch_off, opt)[0][0].t()
    f64_ours = ours(b64)
    ga = torch.autograd.grad((f64_off * proj.double()).sum(), [a for a, _ in pairs])
    gb = torch.autograd.grad((f64_ours * proj.double()).sum(), [b for _, b in pairs])
    d64 = float((f64_off - f64_ours).detach().abs().max()) / max(
        float(f64_off.detach().abs().max()), 1e-30)
    g64 = max(float((x - y).abs().max()) / max(float(x.abs().max()), 1e-30)
              for x, y in zip(ga, gb, strict=True))
    ok &= row(f"network[{label}].forward and gradients in float64", f"max rel {d64:.3g} / "
              f"{g64:.3g}", d64 <= 1e-10 and g64 <= 1e-10)
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--official-git", required=True)
    ap.add_argument("--official-ext", required=True,
                    help="folder holding the built official cpp_wrappers package")
    ap.add_argument("--width", type=int, default=128, help="first_features_dim")
    ap.add_argument("--shard", nargs="*", default=[], help="also the first fragment of these")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    import torch

    torch.set_num_threads(2)
    with tempfile.TemporaryDirectory(prefix="official-point-branch-") as work:
        ref = load_official(a.official_git, a.official_ext, work)
        print(f"# official BingCS/P2-Net {ref.head}; first voxel {ref.opt.first_subsampling_dl} m, "
              f"radius {ref.opt.conv_radius} voxels, limits {OFFICIAL_LIMITS}; tolerance {TOL}")
        clouds = {"surface": surface(70, 0.012, 0)}
        for path in a.shard:
            from p2data.schema import ShardReader

            with ShardReader(path) as r:
                clouds[Path(path).stem] = np.asarray(r.fragment_points(0)[0], np.float32)
        ok = True
        for label, pts in clouds.items():
            print(f"# cloud {label}: {len(pts)} points")
            ok &= compare_pyramid(ref, pts, label)
            ok &= compare_network(ref, pts, a.width, label)
    decisive = [r for r in ROWS if r["decides"]]
    bad = [r["name"] for r in decisive if r["verdict"] != "agree"]
    info = [r["name"] for r in ROWS if not r["decides"] and r["verdict"] != "agree"]
    print(f"official point branch (BingCS/P2-Net@{ref.head}): {len(decisive) - len(bad)} of "
          f"{len(decisive)} comparisons agree" + (f"; differ: {'; '.join(bad)}" if bad else "")
          + (f"; for the record (not decisive): {'; '.join(info)}" if info else ""))
    if a.json:
        a.json.write_text(json.dumps({"official_head": ref.head, "rows": ROWS}, indent=1))
    return 0 if not bad else 1


if __name__ == "__main__":
    sys.exit(main())
