"""A torch Dataset over p2data shards (its items' augmentation: p2net.data.augment; sampling:
p2net.sampling; batching: p2net.collate), the KPConv pyramid built in the workers.

Shards are read only through :mod:`p2data.schema`. HDF5 files are opened lazily in each
worker: the Dataset only counts pairs (opening and closing each file) when it is made.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from torch.utils.data import Dataset

from p2data import schema
from p2data.errors import InputError
from p2data.schema import resolve_shards
from p2net.data.augment import (
    in_view,
    jitter_points,
    normalise_image,
    photometric_jitter,
    random_crop,
    resize_item,
)
from p2net.data.config import DataConfig
from p2net.data.provenance import check_voxel_size
from p2net.data.sampling import sample_spaced
from p2net.model.config import ModelConfig
from p2net.model.pyramid import PyramidConfig, build_pyramid


class ShardPairDataset(Dataset):
    """(image, fragment) pairs of one or more shards as training items.

    Args:
        shards: shard paths (see :func:`resolve_shards` for other forms).
        cfg: item options.

    An item (see :meth:`__getitem__`) is a dict of numpy arrays; :func:`collate` batches
    them into tensors.
    """

    def __init__(self, shards: list[str | Path], cfg: DataConfig = DataConfig(),
                 pyramid: PyramidConfig | None = None) -> None:
        self.paths = resolve_shards(shards)
        self.cfg = cfg
        self.pyramid = pyramid if pyramid is not None else ModelConfig().pyramid()
        self.epoch = 0
        counts = []
        #: the source of every shard (:func:`shard_source`)
        self.sources: list[str] = []
        for p in self.paths:
            with schema.ShardReader(p) as r:  # closed again before any DataLoader forks
                counts.append(len(r))
                check_voxel_size(p, r.attrs, self.pyramid.first_voxel_m)
                self.sources.append(shard_source(r.attrs))
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        #: one lazily opened reader per shard (each DataLoader worker its own)
        self.readers = schema.ReaderCache(self.paths)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def item_sources(self) -> np.ndarray:
        """(len,) the source of every item, in index order."""
        return np.repeat(np.asarray(self.sources, dtype=object), np.diff(self.offsets))

    def set_epoch(self, epoch: int) -> None:
        """Items of another epoch draw other samples (same seed: same draws)."""
        self.epoch = int(epoch)

    def locate(self, index: int) -> tuple[int, int]:
        """(shard number, pair within shard) of a global index."""
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range ({len(self)} items)")
        s = int(np.searchsorted(self.offsets, index, side="right") - 1)
        return s, int(index - self.offsets[s])

    def __getitem__(self, index: int) -> dict:
        """One item.

        Returns:
            image: (3, H, W) float32 normalised RGB; pixel: (C, 2) float32 (u, v) in the
            (cropped/resized) image; point_index: (C,) int64 into ``points``; points:
            (N, 3) float32 fragment points (fragment frame, jittered if asked); features:
            (N, F) float32 input features of the point branch;
            pyramid: KPConv input (see :func:`p2net.model.pyramid.build_pyramid`); K: (3, 3);
            T_world_camera, T_world_fragment: (4, 4); depth: (H, W) float32;
            safe_radius_px (scaled by ``resize``), safe_radius_m: the shard's safe radii;
            index: int.
        """
        s, j = self.locate(index)
        r = self.readers[s]
        pair = r[j]
        attrs = r.attrs
        cfg = self.cfg
        rng = np.random.default_rng([cfg.seed, self.epoch, index])
        image, depth, K = pair.image, pair.depth, pair.K.copy()
        pixel = pair.pixel.astype(np.float64)
        point = pair.point.astype(np.int64)
        scale = cfg.resize
        if cfg.scale_jitter > 0:
            scale *= float(np.exp(rng.uniform(-1, 1) * np.log1p(cfg.scale_jitter)))
        if scale != 1.0:
            image, depth, K, pixel = resize_item(image, depth, K, pixel, scale)
        if cfg.crop_px is not None:
            image, depth, K, pixel, keep = random_crop(image, depth, K, pixel, cfg.crop_px,
                                                        rng)
            point = point[keep]
        if len(point) == 0:
            raise InputError(f"{self.paths[s]}: pair {j} has no correspondence inside the "
                             f"crop of {cfg.crop_px} px; use a larger --crop")
        safe_px = float(attrs["safe_radius_px"]) * scale
        safe_m = float(attrs["safe_radius_m"])
        pick = sample_spaced(pixel, pair.points[point], cfg.num_correspondences,
                             cfg.spacing * safe_px, cfg.spacing * safe_m, rng)
        points = pair.points.astype(np.float32)
        colors = pair.colors
        if cfg.crop_px is not None and cfg.crop_points:
            visible = in_view(points, pair.T_world_camera, pair.T_world_fragment, K,
                               image.shape[:2])
            visible[point[pick]] = True  # labelled points are in view; keep them regardless
            new_index = np.cumsum(visible) - 1
            points, colors = points[visible], colors[visible]
            point = new_index[point]
        if cfg.jitter_m > 0:
            points = points + jitter_points(cfg.jitter_kind, cfg.jitter_m, points.shape, rng)
        img = image.astype(np.float32) / 255.0
        if cfg.photometric > 0:
            img = photometric_jitter(img, cfg.photometric, rng)
        features = np.ones((len(points), 1), np.float32)
        if cfg.point_features == "ones+rgb":
            features = np.concatenate([features, colors.astype(np.float32) / 255.0], axis=1)
        return {
            "image": normalise_image(img, cfg.image_norm),
            "depth": depth.astype(np.float32),
            "pixel": pixel[pick].astype(np.float32),
            "point_index": point[pick],
            "points": points,
            "features": features,
            "pyramid": build_pyramid(points, self.pyramid),
            "K": K,
            "T_world_camera": pair.T_world_camera,
            "T_world_fragment": pair.T_world_fragment,
            "safe_radius_px": safe_px,
            "safe_radius_m": safe_m,
            "index": index,
        }


def shard_source(attrs: dict) -> str:
    """The source a shard's pairs come from, as sampling weights and per-source losses name
    it: ``synthetic`` for a scene of p2data synth (its dataset ends in ``-layout``), else
    the dataset (``tum``, ``7scenes``, ``folder``, ...)."""
    dataset = str(attrs.get("dataset", "unknown"))
    return "synthetic" if schema.is_look_alike(dataset) else dataset
