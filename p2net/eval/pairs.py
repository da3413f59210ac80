"""Evaluation items: the pairs of shards as whole images and whole fragments.

Unlike training items there is no sampling, crop or jitter. Scoring happens at the shard's
own resolution (its depth and intrinsics); only the network's input image is resized. The
KPConv pyramid of a fragment is built only for the first of consecutive pairs that share
it (evaluation runs the point branch once per fragment), decided from the shard alone so
DataLoader workers agree with the main process.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from p2data import features as ff
from p2data import schema
from p2data.geometry.transforms import invert_rigid
from p2data.schema import resolve_shards
from p2net.data.augment import normalise_image, resize_item
from p2net.data.provenance import check_voxel_size
from p2net.model.pyramid import PyramidConfig, build_pyramid


@dataclass(frozen=True)
class NetworkInput:
    """How a checkpoint's network takes its inputs (what it was trained with).

    Attributes:
        resize: scale of the input image (1: the shard's resolution).
        point_features: ``ones`` or ``ones+rgb`` (the point branch's input).
        image_norm: ``imagenet`` or ``per-image`` (p2net.data.augment.normalise_image).
    """

    resize: float = 1.0
    point_features: str = "ones"
    image_norm: str = "imagenet"


class EvalPairs(Dataset):
    """Pairs of shards for evaluation.

    Args:
        shards: shard paths, folders, globs or a manifest (see ``resolve_shards``).
        pyramid: KPConv geometry; None: no network inputs (scoring a features file).
        inputs: how the network takes its image and points.
        clouds: build the point branch's input (False where only images are used, as for
            localisation queries). With a pyramid and clouds, every shard's voxel size must
            be the pyramid's first voxel (else InputError, naming both).
    """

    def __init__(self, shards, pyramid: PyramidConfig | None = None,
                 inputs: NetworkInput = NetworkInput(), clouds: bool = True) -> None:
        self.paths: list[Path] = resolve_shards(shards)
        self.pyramid, self.inputs = pyramid, inputs
        self.resize, self.point_features = inputs.resize, inputs.point_features
        self.clouds = clouds
        self.index: list[tuple[int, int, int]] = []  # (shard, pair, fragment)
        for s, p in enumerate(self.paths):
            with schema.ShardReader(p) as r:
                if pyramid is not None and clouds:
                    check_voxel_size(p, r.attrs, pyramid.first_voxel_m,
                                     "the checkpoint's first voxel (first_voxel_m)")
                frag = r.pair_table()["fragment"]
                self.index += [(s, j, int(f)) for j, f in enumerate(frag)]
        self.readers = schema.ReaderCache(self.paths)

    def __len__(self) -> int:
        return len(self.index)

    def frame_id(self, i: int) -> tuple[str, str, str, int]:
        """(dataset, scene, sequence, frame) of pair i's image, from the shard alone."""
        s, j, _ = self.index[i]
        r = self.readers[s]
        t = r.pair_table()
        return str(r.attrs.get("dataset")), t["scene"], t["sequence"], int(t["frame"][j])

    def new_fragment(self, i: int) -> bool:
        """Whether pair i's fragment differs from pair i-1's."""
        return i == 0 or self.index[i - 1][0::2] != self.index[i][0::2]

    def __getitem__(self, i: int) -> dict:
        """One pair.

        Returns:
            scene, sequence, dataset (the shard's source), shard (path str), pair (index
            in the shard), image_key, fragment_key,
            pair_key (p2data.features keys); depth (H, W) float32 m and K (3, 3) at the
            shard's resolution; T_camera_fragment, T_world_camera, T_world_fragment (4, 4)
            true poses; points (N, 3) float64
            fragment frame; gt_points (G,) int64 points labelled in this pair; with a
            pyramid: image (3, h, w) float32 network input, scale (sx, sy) of it, and for a
            new fragment ``cloud`` (pyramid and features), else None.
        """
        s, j, frag = self.index[i]
        r = self.readers[s]
        t, ft = r.pair_table(), r.fragment_table()
        scene = t["scene"]
        first, last = (int(x) for x in ft["source_frames"][frag])
        fkey = ff.fragment_key(scene, ft["sequence"][frag], first, last)
        ikey = ff.image_key(scene, t["sequence"], int(t["frame"][j]))
        K, T_world_camera = t["K"][j], t["T_world_camera"][j]
        T_world_fragment = ft["T_world_fragment"][frag]
        points, colors = r.fragment_points(frag)
        depth = r.depth(j)
        item = {
            "scene": scene, "sequence": str(t["sequence"]),
            "dataset": str(r.attrs.get("dataset")), "shard": str(self.paths[s]), "pair": j,
            "image_key": ikey,
            "fragment_key": fkey, "pair_key": ff.pair_key(ikey, fkey),
            "depth": depth.astype(np.float32), "K": K.astype(np.float64),
            "T_camera_fragment": invert_rigid(T_world_camera) @ T_world_fragment,
            "T_world_fragment": T_world_fragment, "T_world_camera": T_world_camera,
            "points": points.astype(np.float64),
            "gt_points": np.unique(r.labels(j)[1].astype(np.int64)),
        }
        if self.pyramid is None:  # scoring a features file: no image is decoded
            return item
        image = r.image(j)
        h, w = image.shape[:2]
        if self.resize != 1.0:
            image = resize_item(image, depth, K, np.zeros((0, 2)), self.resize)[0]
        item["scale"] = (image.shape[1] / w, image.shape[0] / h)
        item["image"] = normalise_image(image.astype(np.float32) / 255.0,
                                        self.inputs.image_norm)
        item["cloud"] = None
        if self.clouds and self.new_fragment(i):
            pts = points.astype(np.float32)
            feats = np.ones((len(pts), 1), np.float32)
            if self.point_features == "ones+rgb":
                feats = np.concatenate([feats, colors.astype(np.float32) / 255.0], 1)
            item["cloud"] = {"pyramid": build_pyramid(pts, self.pyramid), "features": feats}
        return item


def cloud_batch(cloud: dict, device: torch.device) -> dict:
    """The point branch's input keys for one cloud (as ``collate`` gives for one item)."""
    pyr = cloud["pyramid"]

    def t(arrs):
        return [torch.from_numpy(a).to(device) for a in arrs]

    return {"points": t(pyr["points"]), "neighbors": t(pyr["neighbors"]),
            "pools": t(pyr["pools"]), "upsamples": t(pyr["upsamples"]),
            "lengths": [torch.tensor([len(p)]) for p in pyr["points"]],
            "features": torch.from_numpy(cloud["features"]).to(device)}


def to_shard_pixels(uv: np.ndarray, scale: tuple[float, float]) -> np.ndarray:
    """(K, 2) pixels of the resized image -> the shard's image (integer centres:
    u = (u' + 0.5) / s - 0.5)."""
    return (uv + 0.5) / np.asarray(scale) - 0.5


def nearest_pixel(uv: np.ndarray) -> np.ndarray:
    """(K, 2) float (u, v) -> (K, 2) int64 pixel whose centre is nearest (halves round up)."""
    return np.floor(uv + 0.5).astype(np.int64)
