"""Earlier layout versions: writing a shard in the 1.x layout (raw images, float depth)
for tools that read only 1.x (and as bench/build_pairs.py's 1.x baseline). Reading every
version is :class:`p2data.schema.read.ShardReader`'s job."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np

from p2data.schema.read import ShardReader


def write_version_1(src: str | Path, dst: str | Path) -> Path:
    """Copy a shard into the 1.1 layout (raw uint8 images, float32 metre depth), for tools
    that read only 1.x shards (and as the 1.x baseline of bench/build_pairs.py)."""
    r = ShardReader(src)
    if r._version == 1:
        r.close()
        shutil.copy(src, dst)
        return Path(dst)
    images = np.stack([r.image(i) for i in range(len(r))])
    depths = np.stack([r.depth(i) for i in range(len(r))])
    v3 = r._version >= 3
    if v3:  # labels back as float32 (their quantised values), the seed attribute back
        labels = [r.labels(i) for i in range(len(r))]
        pixel = np.concatenate([p for p, _, _ in labels]) if labels else np.zeros((0, 2))
        residual = r.depth_residuals()
    r.close()
    shutil.copy(src, dst)
    with h5py.File(dst, "a") as f:
        for k in ("pairs/image_bytes", "pairs/image_offsets", "pairs/depth_units"):
            del f[k]
        del f.attrs["depth_units_per_m"]
        new = [("pairs/image", images), ("pairs/depth", depths)]
        if v3:
            for k in ("pairs/image_origin", "corr/pixel_units", "corr/depth_residual_units"):
                del f[k]
            for k in ("pixel_units_per_px", "depth_residual_units_per_m"):
                del f.attrs[k]
            f.attrs["seed"] = 0
            new += [("corr/pixel", pixel.astype(np.float32)),
                    ("corr/depth_residual", residual.astype(np.float32))]
        for k, v in new:
            chunks = (1, *v.shape[1:]) if v.ndim > 2 else (max(1, min(len(v), 65536 // max(
                1, int(np.prod(v.shape[1:]))))), *v.shape[1:])
            f.create_dataset(k, data=v, chunks=chunks, compression="lzf", shuffle=True,
                             fletcher32=True, track_times=False, maxshape=(None, *v.shape[1:]))
        f.attrs["format_version"] = 1
        f.attrs["format_minor"] = 1
    return Path(dst)
