"""``p2data export --to 2d3dmatr``: the layout 2D3D-MATR (ICCV 2023) trains and tests on.

Peer loader (what this module writes for): vision3d's ``SevenScenes2D3DHardPairDataset``,
github.com/qinzheng93/vision3d at 7c61728,
``vision3d/datasets/registration/sevenscenes/sevenscenes_hard.py``, with the helpers it
calls: ``vision3d/utils/io.py`` (``load_pickle``, ``read_image(as_gray=True)`` through
skimage, ``read_depth_image``: the PNG's values as float) and ``vision3d/array_ops/``
(``back_project``: value / 1000 = metres, ``depth_limit`` 6 m; ``mutual_select`` and
``render`` for its on-the-fly correspondences). What it reads, and what is written::

    DIR/metadata/{train,val,test,trainval}-full.pkl   list of dicts:
        scene_name      str, the folder under DIR/data/
        image_file      "<scene>/<seq>/color_<frame:06d>.<png|jpg>" (relative to DIR/data/)
        depth_file      "<scene>/<seq>/depth_<frame:06d>.png"
        cloud_file      "<scene>/<seq>/cloud_<first:06d>-<last:06d>.npy"
        overlap         float, labelled points / fragment points (the shards' overlap)
        cloud_to_image  (4, 4) float64, fragment frame -> colour camera
    DIR/data/<scene>/camera-intrinsics.txt   the colour camera's 3x3 K (np.loadtxt)
    DIR/data/<scene>/<seq>/color_*.png|jpg   the source's own image bytes
    DIR/data/<scene>/<seq>/depth_*.png       registered depth, 16-bit PNG, millimetres
    DIR/data/<scene>/<seq>/cloud_*.npy       (N, 3) float32 fragment points, fragment frame

The loader derives ids by splitting a file name on '/', '.' and '_' (``_get_frame_name``:
``<scene>/<seq>/<kind>_<id>``; the sequence id is what follows the last '-'), so scene and
sequence names are written with '/', '.' and other unsafe characters replaced by '-'.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from p2data.config import ExportConfig
from p2data.export.base import (
    ExportDir,
    ExportError,
    ExportInputs,
    LeftOut,
    PairRow,
    depth_mm,
    image_type,
    one_camera_per_scene,
    pickle_bytes,
    safe_component,
)
from p2data.progress import progress

log = logging.getLogger(__name__)

NAME = "2d3dmatr"
PEER_LOADER = ("github.com/qinzheng93/vision3d@7c61728 "
               "vision3d/datasets/registration/sevenscenes/sevenscenes_hard.py "
               "(SevenScenes2D3DHardPairDataset)")
#: The subsets the loader takes (``trainval`` = train + val).
SUBSETS = ("train", "val", "test", "trainval")


def val_sequences(pairs: list[PairRow], rule: str) -> set[tuple[str, str]]:
    """(scene, sequence) pairs moved from train to val.

    Args:
        rule: ``last`` (the last train sequence of every scene with two or more, so
            validation views are never next to training views), ``none``, or a comma list
            of ``seq`` or ``scene/seq`` names (each must be a train sequence of the input).

    Raises:
        ExportError: a named sequence that is not a train sequence of the shards.
    """
    train: dict[str, set[str]] = {}
    for p in pairs:
        if p.split == "train":
            train.setdefault(p.scene, set()).add(p.sequence)
    if rule == "none":
        return set()
    if rule == "last":
        return {(sc, max(seqs)) for sc, seqs in train.items() if len(seqs) >= 2}
    out = set()
    for name in (n.strip() for n in rule.split(",") if n.strip()):
        scene, _, seq = name.rpartition("/")
        hits = {(sc, s) for sc, seqs in train.items() for s in seqs
                if s == seq and (not scene or sc == scene)}
        if not hits:
            have = sorted(f"{sc}/{s}" for sc, seqs in train.items() for s in seqs)
            raise ExportError(f"--val-sequences {name}: not a train sequence of the shards "
                              f"(train sequences: {', '.join(have) or 'none'})")
        out |= hits
    return out


def _safe(name: str) -> str:
    # No '.' (the loader cuts the path at the first '.') and no '/' (it splits on '/').
    return safe_component(name, "A-Za-z0-9_+-")


def _names(p: PairRow, ext: str) -> tuple[str, str]:
    scene, seq = _safe(p.scene), _safe(p.sequence)
    base = f"{scene}/{seq}"
    return f"{base}/color_{p.frame:06d}.{ext}", f"{base}/depth_{p.frame:06d}.png"


def _cloud_name(p: PairRow) -> str:
    fr = p.fragment
    return (f"{_safe(fr.scene)}/{_safe(fr.sequence)}/"
            f"cloud_{fr.first:06d}-{fr.last:06d}.npy")


def _npy_bytes(points: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(points, np.float32), allow_pickle=False)
    return buf.getvalue()


def export(inputs: ExportInputs, out: ExportDir, cfg: ExportConfig, left: LeftOut) -> dict:
    """Write the 2D3D-MATR layout of every pair (own and cross pairs alike); returns the
    counts for export.json."""
    pairs, cams = one_camera_per_scene(inputs.pairs, cfg.intrinsics_mismatch, left)
    val = val_sequences(pairs, cfg.val_sequences)
    subsets: dict[str, list[dict]] = {s: [] for s in SUBSETS}
    images: dict[str, tuple[str, str]] = {}
    clouds: dict[str, str] = {}
    renamed = {n: _safe(n) for p in pairs for n in (p.scene, p.sequence) if _safe(n) != n}
    converted = 0
    for p in progress(pairs, len(pairs), "export 2d3dmatr", every=50):
        r = inputs.reader(p.shard)
        if p.image_key not in images:
            data = r.image_bytes(p.index)
            label = f"{inputs.paths[p.shard]} pair {p.index}"
            image_file, depth_file = _names(p, image_type(data, label))
            out.write_bytes(f"data/{image_file}", data)
            units, per_m = r.depth_units(p.index)
            mm, rounded = depth_mm(units, per_m)
            converted += rounded
            ok, png = cv2.imencode(".png", mm)
            if not ok:
                raise ExportError(f"{label}: OpenCV could not encode the depth as 16-bit PNG")
            out.write_bytes(f"data/{depth_file}", png.tobytes())
            images[p.image_key] = (image_file, depth_file)
        if p.fragment.key not in clouds:
            clouds[p.fragment.key] = _cloud_name(p)
            if not out.has(f"data/{clouds[p.fragment.key]}"):
                out.write_bytes(f"data/{clouds[p.fragment.key]}",
                                _npy_bytes(inputs.fragment_points(p.fragment)))
        image_file, depth_file = images[p.image_key]
        entry = {"scene_name": _safe(p.scene), "image_file": image_file,
                 "depth_file": depth_file, "cloud_file": clouds[p.fragment.key],
                 "overlap": float(p.overlap),
                 "cloud_to_image": np.asarray(p.T_camera_fragment(), np.float64)}
        subset = "val" if (p.scene, p.sequence) in val else \
            "train" if p.split == "train" else "test"
        subsets[subset].append(entry)
        if subset in ("train", "val"):
            subsets["trainval"].append(entry)
    for scene, (K, _) in cams.items():
        out.write(f"data/{_safe(scene)}/camera-intrinsics.txt",
                  lambda t, K=K: np.savetxt(t, K, fmt="%.10g"))
    for name, entries in subsets.items():
        out.write_bytes(f"metadata/{name}-full.pkl", pickle_bytes(entries), replace=True)
    if converted:
        left.note("depth converted to millimetres (rounded, at most 0.5 mm)",
                  f"{converted} depth maps")
    if renamed:
        left.note("names with characters the loader splits on, written with '-'", renamed)
    return {"pairs": len(pairs), "images": len(images), "fragments": len(clouds),
            "subsets": {k: len(v) for k, v in subsets.items()},
            "val_sequences": sorted(f"{sc}/{s}" for sc, s in val),
            "peer_loader": PEER_LOADER}
