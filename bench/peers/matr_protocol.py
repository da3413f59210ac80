"""The matr protocol judged by its authors' code: vision3d's own metric functions, as
2D3D-MATR's experiments/*/eval.py calls them, on the matches our evaluator scored.

    p2net-eval --protocol matr --checkpoint RUN/step-N.pt --shards ... \\
        --export-matches M.h5 --results R.json
    python bench/peers/matr_protocol.py --vision3d VISION3D_CHECKOUT --matches M.h5 \\
        [--matr 2D3DMATR_CHECKOUT] [--min-pairs 200]

``VISION3D_CHECKOUT``: a clone of github.com/qinzheng93/vision3d (bare or not: a bare git
directory is checked out to a temporary folder). ``--matr``: a clone of
github.com/minhaolee/2D3DMATR, whose experiments/2d3dmatr.7scenes.*/config.py gives the
thresholds (read from the file, not typed here; it needs easydict: pip install easydict);
without it the thresholds in M.h5 are used.

Per pair and per method of M.h5, as eval.py does:
- IR: ``evaluate_correspondences(pcd_corr_points, img_corr_points, transform,
  positive_radius=cfg.eval.acceptance_radius)["inlier_ratio"]`` (0 without matches);
- FMR: ``float(inlier_ratio >= cfg.eval.inlier_ratio_threshold)``;
- RR: with >= 4 matches, ``registration_with_pnp_ransac(pcd_corr_points, img_corr_pixels
  (h, w), intrinsics, num_iterations=cfg.ransac.num_iterations,
  distance_tolerance=cfg.ransac.distance_tolerance)``, then ``registration_rmse(pcd_points,
  transform, estimated) < cfg.eval.rmse_threshold``;
- the means: per scene, then over scenes (eval.py's SummaryBoard of scene means).

Compared with ours (stored per pair in M.h5): IR and FMR must be identical, RR equal on at
least 99 % of pairs. Seeding: OpenCV's RANSAC seeds its generator with a constant on every
call (cv::RNG((uint64)-1) in its RANSACPointSetRegistrator), so both sides' PnP-RANSAC are
functions of their inputs; this script also checks that two calls on the same pair agree.

vision3d is imported from the checkout as it is, with two stand-ins recorded in the output:
its compiled extension ``vision3d.ext`` (none of the functions used calls it; importing
``vision3d.array_ops`` asserts its names exist) and ``np.float`` (removed in numpy 1.24;
vision3d.utils.opencv casts with it) set to ``float``.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import types
from collections import defaultdict
from pathlib import Path

import h5py
import numpy as np


def checkout(repo: Path, tmp: Path, name: str) -> Path:
    """A work tree of ``repo`` (itself when it has one)."""
    if (repo / ".git").exists() or not (repo / "HEAD").exists():
        return repo
    out = tmp / name
    out.mkdir()
    archive = subprocess.run(["git", "--git-dir", str(repo), "archive", "HEAD"], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(out)], input=archive, check=True)
    return out


def import_vision3d(root: Path):
    """vision3d's metric functions from ``root`` (stand-ins: see the module docstring)."""
    if not hasattr(np, "float"):
        np.float = float  # vision3d.utils.opencv: corr_points.astype(np.float)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from peer_loaders import _stub_vision3d_ext  # the stand-in the loader bench registers

    _stub_vision3d_ext()
    sys.path.insert(0, str(root))
    from vision3d.array_ops import evaluate_correspondences, registration_rmse
    from vision3d.utils.opencv import registration_with_pnp_ransac
    return evaluate_correspondences, registration_rmse, registration_with_pnp_ransac


def matr_config(root: Path) -> dict:
    """The 7-Scenes experiment's eval and ransac values from 2D3D-MATR's own config.py."""
    path = sorted(root.glob("experiments/2d3dmatr.7scenes.*/config.py"))[0]
    # its module level makes output folders under /workspace with vision3d's ensure_dir:
    # a stand-in that makes none while it is read
    io = types.ModuleType("vision3d.utils.io")
    io.ensure_dir = lambda *a, **k: None
    saved = sys.modules.get("vision3d.utils.io")
    sys.modules["vision3d.utils.io"] = io
    spec = importlib.util.spec_from_file_location("matr_config", path)
    cfg_mod = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(cfg_mod)
        cfg = cfg_mod.make_cfg()
    finally:
        if saved is None:
            del sys.modules["vision3d.utils.io"]
        else:
            sys.modules["vision3d.utils.io"] = saved
    return {"acceptance_radius": cfg.eval.acceptance_radius,
            "inlier_ratio_threshold": cfg.eval.inlier_ratio_threshold,
            "rmse_threshold": cfg.eval.rmse_threshold,
            "distance_tolerance": cfg.ransac.distance_tolerance,
            "num_iterations": cfg.ransac.num_iterations, "source": str(path.relative_to(root))}


def judge(matches: Path, fns, cfg: dict) -> dict:
    evaluate_correspondences, registration_rmse, pnp = fns
    out: dict = {"methods": {}, "config": cfg}
    with h5py.File(matches, "r") as f:
        frags = f["fragments"]
        for method in [k for k in f if k != "fragments"]:
            rows = []
            for key in sorted(f[method], key=int):
                g = f[method][key]
                a = dict(g.attrs)
                pcd = g["pcd_corr_points"][()]
                img_pts = g["img_corr_points"][()]
                pix = g["img_corr_pixels"][()]
                T, K = a["T_camera_fragment"], a["K"]
                if len(pcd) > 0:
                    ir = float(evaluate_correspondences(
                        pcd, img_pts, T, positive_radius=cfg["acceptance_radius"])["inlier_ratio"])
                else:
                    ir = 0.0
                fmr = float(ir >= cfg["inlier_ratio_threshold"])
                rr, rmse = 0.0, float("nan")
                if len(pcd) >= 4:
                    hw = pix[:, ::-1]  # eval.py passes (h, w) pixels; vision3d swaps them
                    est = pnp(pcd, hw, K, num_iterations=cfg["num_iterations"],
                              distance_tolerance=cfg["distance_tolerance"])
                    if est is not None:
                        points = frags[a["fragment"]][()]
                        rmse = float(registration_rmse(points, T, est))
                        rr = float(rmse < cfg["rmse_threshold"])
                rows.append({"scene": a["scene"], "sequence": a["sequence"], "ir": ir,
                             "fmr": fmr, "rr": rr, "rmse": rmse,
                             "ours_ir": float(a["inlier_ratio"]),
                             "ours_fmr": float(a["feature_matching_recall"]),
                             "ours_rr": float(a["registration_recall"]),
                             "ours_rmse": float(a["rmse_m"]), "pnp_args": (pcd, hw, K)
                             if len(pcd) >= 4 else None})
            out["methods"][method] = rows
    return out


def scene_means(rows: list[dict], key: str) -> tuple[dict, float]:
    by: dict[str, list[float]] = defaultdict(list)
    for r in rows:
        by[r["scene"]].append(r[key])
    per = {s: float(np.mean(v)) for s, v in sorted(by.items())}
    return per, float(np.mean(list(per.values()))) if per else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vision3d", type=Path, required=True)
    ap.add_argument("--matches", type=Path, required=True, help="p2net-eval --export-matches")
    ap.add_argument("--matr", type=Path, default=None, help="a 2D3DMATR clone (its config)")
    ap.add_argument("--min-pairs", type=int, default=200)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        fns = import_vision3d(checkout(a.vision3d.resolve(), Path(tmp), "vision3d"))
        if a.matr is not None:
            cfg = matr_config(checkout(a.matr.resolve(), Path(tmp), "matr"))
        else:
            import json
            with h5py.File(a.matches, "r") as f:
                th = json.loads(f.attrs["thresholds"])
            cfg = {"acceptance_radius": th["inlier_m"],
                   "inlier_ratio_threshold": th["fmr_inlier_ratio"],
                   "rmse_threshold": th["registration_rmse_m"],
                   "distance_tolerance": th["pnp_reprojection_px"],
                   "num_iterations": th["pnp_iterations"], "source": str(a.matches)}
        res = judge(a.matches, fns, cfg)
    print(f"thresholds from {cfg['source']}: acceptance_radius {cfg['acceptance_radius']}, "
          f"inlier_ratio_threshold {cfg['inlier_ratio_threshold']}, rmse_threshold "
          f"{cfg['rmse_threshold']}, PnP-RANSAC {cfg['num_iterations']} iterations at "
          f"{cfg['distance_tolerance']} px")
    print("stand-ins: vision3d.ext (not built; not called), np.float = float")
    ok = True
    total = 0
    for method, rows in res["methods"].items():
        n = len(rows)
        total = max(total, n)
        sources = sorted({r["scene"] for r in rows})
        ir_same = sum(r["ir"] == r["ours_ir"] for r in rows)
        fmr_same = sum(r["fmr"] == r["ours_fmr"] for r in rows)
        rr_same = sum(r["rr"] == r["ours_rr"] for r in rows)
        ir_diff = max((abs(r["ir"] - r["ours_ir"]) for r in rows), default=0.0)
        both = [abs(r["rmse"] - r["ours_rmse"]) for r in rows
                if np.isfinite(r["rmse"]) and np.isfinite(r["ours_rmse"])]
        # determinism: the first pair with matches registered twice by vision3d
        again = next((r for r in rows if r["pnp_args"] is not None), None)
        det = "-"
        if again is not None:
            pnp = fns[2]
            e1 = pnp(*again["pnp_args"], num_iterations=cfg["num_iterations"],
                     distance_tolerance=cfg["distance_tolerance"])
            e2 = pnp(*again["pnp_args"], num_iterations=cfg["num_iterations"],
                     distance_tolerance=cfg["distance_tolerance"])
            det = "yes" if (e1 is None and e2 is None) or np.array_equal(e1, e2) else "NO"
        means = {k: (scene_means(rows, k)[1], scene_means(rows, "ours_" + k)[1])
                 for k in ("ir", "fmr", "rr")}
        verdict = ir_same == n and fmr_same == n and rr_same >= 0.99 * n
        ok &= verdict
        print(f"{method}: {n} pairs from {', '.join(sources)}: IR identical on {ir_same}/{n} "
              f"(max |diff| {ir_diff:.2e}), FMR identical on {fmr_same}/{n}, RR equal on "
              f"{rr_same}/{n} ({100 * rr_same / max(1, n):.1f} %; RMSE of the {len(both)} "
              f"pairs registered by both: max |diff| {max(both, default=0.0):.1e} m); PnP "
              f"twice on one pair "
              f"gives the same pose: {det}; mean of scene means vision3d / ours: IR "
              f"{means['ir'][0]:.4f} / {means['ir'][1]:.4f}, FMR {means['fmr'][0]:.4f} / "
              f"{means['fmr'][1]:.4f}, RR {means['rr'][0]:.4f} / {means['rr'][1]:.4f} -> "
              f"{'agree' if verdict else 'DIFFER'}")
        for r in rows:
            if r["rr"] != r["ours_rr"]:
                print(f"  RR differs: {r['scene']}/{r['sequence']}: vision3d RMSE "
                      f"{r['rmse']:.4f} m, ours {r['ours_rmse']:.4f} m")
    if total < a.min_pairs:
        print(f"only {total} pairs (< --min-pairs {a.min_pairs}): not enough to judge")
        ok = False
    print(f"matr protocol judge: {'PASS' if ok else 'FAIL'}")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
