"""Oracle features of a shard (descriptors that are the true 3D positions), shared by the
test modules that score features files (a test module never imports another)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from p2data import features as ff
from p2data import schema
from p2data.geometry.transforms import invert_rigid
from p2net.eval.metrics import backproject_pixels
from p2net.eval.pairs import EvalPairs


def oracle_pairs(shard: Path, out: Path, n: int = 400, seed: int = 0) -> Path:
    """Per-pair groups whose descriptors are the true 3D positions (fragment frame): n
    labelled pixels, back-projected with the registered depth and the true pose, and their
    labelled points as xyz."""
    rng = np.random.default_rng(seed)
    data = EvalPairs([shard])
    reader = schema.ShardReader(shard)
    with ff.FeaturesWriter(out, "oracle") as w:
        for i in range(len(data)):
            it = data[i]
            pixel, point, _ = reader.labels(it["pair"])
            pick = rng.choice(len(pixel), min(n, len(pixel)), replace=False)
            uv = pixel[pick].astype(np.float64)
            X = backproject_pixels(uv, it["depth"], it["K"], invert_rigid(it["T_camera_fragment"]))
            P = it["points"][point[pick]]
            w.write_pair(it["pair_key"], ff.ImageFeatures(uv, X),
                         ff.FragmentFeatures(P, xyz=P))
    reader.close()
    return out
