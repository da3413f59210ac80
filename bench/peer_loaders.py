"""Run a peer project's own loader on a `p2data export` and save what it produced.

Run with the PEER's Python environment (not ours: the peers need numpy < 1.24, which has
``np.float``), from a checkout of the peer's repository::

    python bench/peer_loaders.py vision3d --checkout ~/src/vision3d --export EXPORT_DIR \\
        --subset test --out v3d.npz
    python bench/peer_loaders.py p2net --checkout ~/src/P2-Net --export EXPORT_DIR \\
        --mode train --out p2n.npz

then compare with our shards in our environment (``bench/export_agreement.py``).

- ``vision3d``: ``SevenScenes2D3DHardPairDataset(EXPORT_DIR, subset,
  return_corr_indices=True)`` (mutual nearest neighbours, 8 px, 3.75 cm: its defaults),
  item by item; for an export of RGB-D Scenes v2 shards (``metadata/<subset>.pkl``, no
  ``-full``) ``RGBDScenes2D3DHardPairDataset`` of ``rgbdscenes/rgbdscenes.py`` the same
  way, and its ``image_id`` / ``cloud_id`` are saved too. Its compiled extension
  ``vision3d.ext`` is not built: neither class calls any of its functions, so a stand-in
  module whose functions raise is registered (importing ``vision3d.array_ops`` asserts the
  names exist), and the class's module is imported without the datasets package's
  ``__init__`` (which imports every other dataset and their dependencies). Saved per item:
  the loader's correspondences, its back-projected depth (``back_project(...,
  return_matrix=True)``) and its transformed cloud (``apply_transform``), so that every
  3D residual is computed with the loader's own geometry.
- ``p2net``: ``data.dl_p2net.P2NETMatchDataset`` (``--mode train``) or
  ``data.dl_test.P2NETMatchDataset`` (``--mode test``) with the checkout's option
  defaults, ``--data_dir EXPORT_DIR --img_dir EXPORT_DIR/img``, batch size 1; its
  ``cpp_wrappers`` must be compiled as its README says. Saved per item: the pair id,
  the sampled point indices and pixels, the image's shape, and for ``test`` the valid-depth
  mask's share.

Nothing of the peer's code is copied here; the script imports it from ``--checkout``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import types
from pathlib import Path

import numpy as np


def _stub_vision3d_ext() -> None:
    mod = types.ModuleType("vision3d.ext")

    def __getattr__(name):  # noqa: N807  (a module-level __getattr__, PEP 562)
        if name.startswith("__"):
            raise AttributeError(name)

        def missing(*args, **kwargs):
            raise RuntimeError(f"vision3d.ext.{name} is not built (bench stand-in)")
        return missing

    mod.__getattr__ = __getattr__
    sys.modules["vision3d.ext"] = mod


def _package_without_init(name: str, folder: Path) -> None:
    """Register package ``name`` at ``folder`` without running its __init__.py."""
    mod = types.ModuleType(name)
    mod.__path__ = [str(folder)]
    sys.modules[name] = mod


def run_vision3d(args) -> dict:
    root = Path(args.checkout).resolve()
    sys.path.insert(0, str(root))
    _stub_vision3d_ext()
    # vision3d/datasets/registration/__init__.py imports every other dataset of the
    # package (and with them open3d 0.11, ipdb, ...): import the 7-Scenes module alone.
    _package_without_init("vision3d.datasets.registration",
                          root / "vision3d/datasets/registration")
    rgbd = (Path(args.export) / f"metadata/{args.subset}.pkl").is_file()
    if rgbd:
        mod = importlib.import_module("vision3d.datasets.registration.rgbdscenes.rgbdscenes")
        cls = mod.RGBDScenes2D3DHardPairDataset
    else:
        mod = importlib.import_module(
            "vision3d.datasets.registration.sevenscenes.sevenscenes_hard")
        cls = mod.SevenScenes2D3DHardPairDataset
    print(f"loader: {cls.__module__}.{cls.__name__}", flush=True)
    ops = importlib.import_module("vision3d.array_ops")
    ds = cls(str(args.export), args.subset, return_corr_indices=True)
    n = len(ds) if args.max_items is None else min(len(ds), args.max_items)
    out: dict[str, list] = {k: [] for k in ("image_file", "cloud_file", "pixels", "indices",
                                            "point_map", "cloud_in_camera", "image_hw",
                                            "image_id", "cloud_id", "scene_name")}
    for i in range(n):
        d = ds[i]
        pm = ops.back_project(d["depth"].astype(np.float64), d["intrinsics"].astype(np.float64),
                              depth_limit=6.0, return_matrix=True)
        cam = ops.apply_transform(d["points"].astype(np.float64),
                                  d["transform"].astype(np.float64))
        out["image_file"].append(d["image_file"])
        out["cloud_file"].append(d["cloud_file"])
        out["pixels"].append(np.asarray(d["img_corr_pixels"], np.int32))
        out["indices"].append(np.asarray(d["pcd_corr_indices"], np.int64))
        out["point_map"].append(pm.astype(np.float32))
        out["cloud_in_camera"].append(cam.astype(np.float32))
        out["image_hw"].append((int(d["image_h"]), int(d["image_w"])))
        out["image_id"].append(str(d["image_id"]))
        out["cloud_id"].append(str(d["cloud_id"]))
        out["scene_name"].append(str(d["scene_name"]))
        print(f"{i + 1}/{n} {d['image_file']} x {d['cloud_file']}: "
              f"{len(d['pcd_corr_indices'])} correspondences", flush=True)
    return out


def run_p2net(args) -> dict:
    root = Path(args.checkout).resolve()
    sys.path.insert(0, str(root))
    opts = importlib.import_module("options.opt_p2net" if args.mode == "train"
                                   else "options.opt_evaluation")
    o = opts.Options()
    o.initialize()
    opt = o.parser.parse_args(["--data_dir", str(args.export),
                               "--img_dir", str(Path(args.export) / "img")])
    opt.batchsize = 1
    loader = importlib.import_module("data.dl_p2net" if args.mode == "train"
                                     else "data.dl_test")
    ds = loader.P2NETMatchDataset(opt, args.mode)
    n = len(ds) if args.max_items is None else min(len(ds), args.max_items)
    out: dict[str, list] = {k: [] for k in ("pair_id", "indices", "pixels", "image_shape",
                                            "points", "valid_depth")}
    for i in range(n):
        item = ds[i]
        # [num_layers, images, valid_depth_masks, (KPConv inputs...), stack_lengths,
        #  anc_keypts_list, pos_keypts_list, backup_points, ply_ids]
        ids, pos, anc, lengths = item[-1], item[-3], item[-4], item[-5]
        out["pair_id"].append(str(ids[0][0]))
        out["indices"].append(np.asarray(anc[0], np.int64))
        out["pixels"].append(np.asarray(pos[0], np.float32).T)
        out["image_shape"].append(tuple(np.asarray(item[1]).shape))
        out["points"].append(int(lengths[0]))
        masks = item[2]
        out["valid_depth"].append(float(np.mean(masks[0])) if len(masks) else float("nan"))
        print(f"{i + 1}/{n} {ids[0][0]}: image {np.asarray(item[1]).shape}, "
              f"{int(lengths[0])} points, {len(anc[0])} sampled labels", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("peer", choices=["vision3d", "p2net"])
    ap.add_argument("--checkout", required=True, help="the peer repository's folder")
    ap.add_argument("--export", required=True, type=Path, help="a p2data export folder")
    ap.add_argument("--subset", default="test", help="vision3d: train, val, test, trainval")
    ap.add_argument("--mode", default="train", choices=["train", "test"], help="p2net")
    ap.add_argument("--max-items", type=int, default=None)
    ap.add_argument("--out", required=True, type=Path, help=".npz of what the loader gave")
    args = ap.parse_args()
    if not hasattr(np, "float"):
        # The peers' code calls np.float (removed in numpy 1.24): say so, do not hide it.
        sys.exit("this numpy has no np.float: run with the peer's environment (numpy < 1.24)")
    out = run_vision3d(args) if args.peer == "vision3d" else run_p2net(args)
    flat = {}
    for k, v in out.items():
        if v and isinstance(v[0], np.ndarray):
            for i, a in enumerate(v):
                flat[f"{k}/{i}"] = a
        else:
            flat[k] = np.array(v)
    np.savez_compressed(args.out, **flat)
    print(f"{args.out}: {len(next(iter(out.values())))} items")


if __name__ == "__main__":
    main()
