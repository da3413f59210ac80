"""`p2data export --to 2d3dmatr` of RGB-D Scenes v2 shards: the layout of vision3d's
RGBDScenes2D3DHardPairDataset (the files read back as that class reads them: pickle,
np.loadtxt, cv2.imread)."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from p2data import schema
from p2data.config import ExportConfig
from p2data.export.base import ExportError
from p2data.stages.export import export
from tests.conftest import RGBDSCENES as SCENE


def _load(path: Path):
    with open(path, "rb") as fh:  # a file this test's export wrote
        return pickle.load(fh)


@pytest.mark.slow
def test_export_for_vision3d_rgbdscenes_class(rgbdscenes_pairs, tmp_path):
    pairs = rgbdscenes_pairs
    out = tmp_path / "matr"
    doc = json.loads(export(ExportConfig("2d3dmatr", (str(pairs / "manifest.json"),),
                                         out)).read_text())
    assert "rgbdscenes.py (RGBDScenes2D3DHardPairDataset)" in doc["counts"]["peer_loader"]
    # The class reads metadata/<subset>.pkl for train, val and test (no -full, no trainval).
    assert sorted(p.name for p in (out / "metadata").iterdir()) == [
        "test.pkl", "train.pkl", "val.pkl"]
    meta = {s: _load(out / "metadata" / f"{s}.pkl") for s in ("train", "val", "test")}
    assert meta["val"] == [] and len(meta["train"]) == 16 and len(meta["test"]) == 8
    seen = set()
    for subset, entries in meta.items():
        for e in entries:
            assert set(e) == {"scene_name", "image_file", "depth_file", "cloud_file",
                              "overlap", "cloud_to_image"}
            video = e["image_file"].split("/")[0]
            assert e["scene_name"] == video and video.startswith(f"{SCENE}-scene_")
            assert (subset == "test") == video.endswith("scene_11")
            K = np.loadtxt(out / "data" / e["scene_name"] / "camera-intrinsics.txt")
            np.testing.assert_allclose(K, [[570.3, 0, 320], [0, 570.3, 240], [0, 0, 1]])
            for key in ("image_file", "depth_file", "cloud_file"):
                assert (out / "data" / e[key]).is_file()
            # The class's ids: the base name up to '.', after its first '_'.
            image_id = Path(e["image_file"]).name.split(".")[0].split("_")[1]
            cloud_id = Path(e["cloud_file"]).name.split(".")[0].split("_")[1]
            assert image_id.isdigit() and cloud_id.replace("-", "").isdigit()
            # Its test script writes <scene_name>/<image_id>_<cloud_id>.npz: never twice.
            assert (e["scene_name"], image_id, cloud_id) not in seen
            seen.add((e["scene_name"], image_id, cloud_id))
            assert e["cloud_to_image"].shape == (4, 4)
    # Depth in millimetres (the class back-projects value / 1000), from the 1/10 mm shards.
    r = schema.ShardReader(pairs / SCENE / "scene_11.h5")
    p = r[2]
    e = next(x for x in meta["test"] if x["image_file"].endswith(f"color_{p.frame:06d}.png"))
    mm = cv2.imread(str(out / "data" / e["depth_file"]), cv2.IMREAD_UNCHANGED)
    assert mm.dtype == np.uint16
    np.testing.assert_allclose(mm / 1000.0, p.depth, atol=5e-4 + 1e-6)
    assert doc["conversions"]["depth converted to millimetres (rounded, at most 0.5 mm)"]


def test_export_refuses_mixed_sources(rgbdscenes_pairs, tmp_path, synth_pairs):
    pairs = rgbdscenes_pairs
    with pytest.raises(ExportError, match="mix rgbdscenes with 7scenes: .*separate folders"):
        export(ExportConfig("2d3dmatr", (str(pairs / "manifest.json"),
                                         str(synth_pairs / "manifest.json")), tmp_path / "m"))
