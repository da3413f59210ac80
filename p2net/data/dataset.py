"""A torch Dataset over p2data shards (its items' augmentation: p2net.augment; sampling:
p2net.sampling; batching: p2net.collate), the KPConv pyramid built in the workers.

Shards are read only through :mod:`p2data.schema`. HDF5 files are opened lazily in each
worker: the Dataset only counts pairs (opening and closing each file) when it is made.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from torch.utils.data import Dataset

from p2data import schema
from p2data.errors import InputError
from p2data.fields import content_field
from p2data.schema import resolve_shards
from p2net.data.augment import (
    IMAGE_NORMS,
    JITTER_KINDS,
    in_view,
    jitter_points,
    normalise_image,
    photometric_jitter,
    random_crop,
    resize_item,
)
from p2net.data.provenance import check_voxel_size
from p2net.data.sampling import sample_spaced
from p2net.model.p2net import ModelConfig
from p2net.model.pyramid import PyramidConfig, build_pyramid


@dataclass(frozen=True)
class DataConfig:
    """What each item holds.

    Attributes:
        num_correspondences: C, correspondences sampled per item.
        spacing: sampled correspondences are at least ``spacing`` safe radii apart, both
            in the image (R_I, px) and in the fragment (R_P, m), as the paper samples over
            the whole image: every other sample is then a true negative. 0 = uniform
            sampling (samples may crowd inside one another's safe radius).
        crop_px: square random crop size (None: full image). A crop keeps the
            correspondences inside it.
        crop_points: with a crop, also drop the fragment points outside the crop's view
            frustum (cheaper, but KPConv then sees a cut fragment; evaluation never crops).
        resize: image scale factor applied before cropping (1 = none); K, the labels and
            the pixel safe radius are scaled with it.
        scale_jitter: training images are resized by ``resize`` times a factor drawn
            log-uniformly from [1 / (1 + s), 1 + s] (0 = none): the same metric fragment
            seen at other image scales, as another sensor or distance gives them.
        jitter_m: point jitter per axis (0 = none): the std of zero-mean Gaussian jitter
            (``jitter_kind`` ``gaussian``), or the width a of U[0, a) (``uniform``: the
            official loader's ``rand() * aug_noise``, a per-point offset of mean a / 2 and
            std a / sqrt(12)).
        jitter_kind: ``gaussian`` or ``uniform``.
        image_norm: ``imagenet`` or ``per-image`` (see :func:`normalise_image`).
        point_features: input feature of each point: ``ones`` (the paper: geometry only)
            or ``ones+rgb`` (a constant 1 and the point's colour in [0, 1]).
        photometric: strength s of training-time photometric augmentation of the image
            (0 = none): brightness, contrast and saturation each scaled by a factor drawn
            from [1 - s, 1 + s], then a Gaussian blur of sigma drawn from [0, 2 s] px (at
            the network's resolution). Labels are unchanged; validation items never get it.
        seed: base seed; item randomness is seeded from (seed, epoch, index).
    """

    num_correspondences: int = content_field(128)
    spacing: float = content_field(1.0)
    crop_px: int | None = content_field(None)
    crop_points: bool = content_field(False)
    resize: float = content_field(1.0)
    scale_jitter: float = content_field(0.0)
    jitter_m: float = content_field(0.005)
    jitter_kind: str = content_field("gaussian")
    image_norm: str = content_field("imagenet")
    point_features: str = content_field("ones")
    photometric: float = content_field(0.0)
    seed: int = content_field(0)

    def __post_init__(self) -> None:
        if self.point_features not in POINT_FEATURES:
            raise InputError(f"point_features must be one of {', '.join(POINT_FEATURES)}, got "
                             f"{self.point_features!r}")
        if self.num_correspondences < 1:
            raise InputError(f"num_correspondences must be >= 1, got {self.num_correspondences}")
        if not 0 <= self.photometric < 1:
            raise InputError(f"photometric must be in [0, 1), got {self.photometric}")
        if self.spacing < 0 or self.jitter_m < 0 or not self.resize > 0 or \
                self.scale_jitter < 0:
            raise InputError(f"spacing, jitter_m and scale_jitter must be >= 0 and resize > 0, "
                             f"got {self.spacing}, {self.jitter_m}, {self.scale_jitter}, "
                             f"{self.resize}")
        if self.jitter_kind not in JITTER_KINDS:
            raise InputError(f"jitter_kind must be one of {', '.join(JITTER_KINDS)}, got "
                             f"{self.jitter_kind!r}")
        if self.image_norm not in IMAGE_NORMS:
            raise InputError(f"image_norm must be one of {', '.join(IMAGE_NORMS)}, got "
                             f"{self.image_norm!r}")


#: Input channels of the point branch per choice of point features.
POINT_FEATURES = {"ones": 1, "ones+rgb": 4}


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
            pyramid: KPConv input (see :func:`p2net.pyramid.build_pyramid`); K: (3, 3);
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
