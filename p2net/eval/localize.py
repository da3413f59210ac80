"""Visual localisation on 7-Scenes-style splits: each test image against a map of training
fragments, with PnP-RANSAC on 2D-3D matches.

Protocol (what visual localisation papers report on 7-Scenes: median translation and
rotation errors and the share of images within 5 cm and 5 degrees, per scene):

- queries: the colour images of the query shards (built with ``--split test``), each once;
  a query is an RGB image: its keypoints may lie anywhere (its depth is not used to find
  or judge them).
- map: the fragments of the map shards (``--split train``), their keypoints in the world
  frame.
- candidates, by one of two retrievals (the table's footer names the one used):
  ``retrieval="oracle"``: the ``map_fragments`` map fragments that overlap the query most,
  counted with the ground-truth pose (map points that project into the image with a depth
  that agrees with the query's within 5 cm). This is an oracle, as in pair-wise 2D-3D
  matching protocols; what is measured is matching plus PnP, not image retrieval.
  ``retrieval=PAIRS.txt``: an image-retrieval list in hloc's pairs format
  (:mod:`p2net.retrieval`); the candidates are the map fragments that hold the query's
  ``retrieval_top_k`` best database images, in rank order, as localisation papers do.
- pose: mutual nearest neighbours between the query's descriptors and the union of the
  candidates', then OpenCV PnP-RANSAC (the evaluation's thresholds) and Levenberg-Marquardt
  on the inliers. A failed PnP counts as an infinite error.
- memory: the map keeps, per fragment and method, its ``keypoints`` keypoints (positions
  and descriptors: 128-D float32 at 2000 keypoints is ~1 MB per fragment, so a full
  7-Scenes training split of ~800 fragments holds ~0.8 GB); pyramids are built one fragment
  at a time.
- trivial baseline, always reported: the pose of the best candidate's first fused frame
  (what an image-retrieval baseline answers). A method is worth its matching when it beats
  this row.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from p2data import atomic, schema
from p2data import features as ff
from p2data.geometry.transforms import invert_rigid, transform_points
from p2data.progress import progress
from p2data.schema import resolve_shards
from p2net.data.provenance import TrainingFrames, check_voxel_size, overlap_warning
from p2net.eval import retrieval
from p2net.eval.config import LocalizeConfig, Thresholds
from p2net.eval.extract import load_models
from p2net.eval.matching import mutual_nn
from p2net.eval.metrics import pnp_pose, pose_errors, top_keypoints
from p2net.eval.pairs import EvalPairs, NetworkInput
from p2net.eval.retrieval import ORACLE
from p2net.eval.tables import summarize_localization
from p2net.model.config import ModelConfig, keypoint_budget
from p2net.model.pyramid import build_pyramid
from p2net.train.checkpoints import pick_device

log = logging.getLogger(__name__)

#: Row of the trivial baseline (see :func:`_retrieval_pose`).
RETRIEVAL = "retrieval pose (best candidate's frame)"
#: Map points per fragment used to count overlap (every n-th point).
_OVERLAP_STRIDE = 7
_OVERLAP_DEPTH_M = 0.05


@dataclass
class MapFragment:
    key: str
    ref: tuple[str, str, int, int]  # scene, sequence, first and last frame fused
    points: np.ndarray  # (N, 3) fragment frame
    colors: np.ndarray  # (N, 3) uint8
    T_world_fragment: np.ndarray
    shard: str
    feats: dict = field(default_factory=dict)  # method -> (xyz_world, desc)
    _sample: tuple | None = field(default=None, repr=False, compare=False)

    def overlap_sample(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x, y, z (each contiguous) of every _OVERLAP_STRIDE-th point, made once: what
        :func:`overlap_counts` projects into every query."""
        if self._sample is None:
            pts = self.points[::_OVERLAP_STRIDE]
            self._sample = tuple(np.ascontiguousarray(pts[:, i], np.float64) for i in range(3))
        return self._sample


def read_map(shards, first_voxel_m: float | None = None) -> list[MapFragment]:
    """Every fragment of the map shards once; with ``first_voxel_m`` (a network's), shards
    of another voxel size are refused."""
    out: dict[str, MapFragment] = {}
    for p in resolve_shards(shards):
        with schema.ShardReader(p) as r:
            if first_voxel_m is not None:
                check_voxel_size(p, r.attrs, first_voxel_m,
                                 "the checkpoint's first voxel (first_voxel_m)")
            ft = r.fragment_table()
            for f in range(r.sizes()["fragments"]):
                first, last = (int(x) for x in ft["source_frames"][f])
                ref = (str(r.attrs["scene"]), ft["sequence"][f], first, last)
                key = ff.fragment_key(*ref)
                if key not in out:
                    pts, colors = r.fragment_points(f)
                    out[key] = MapFragment(key, ref, pts.astype(np.float64), colors,
                                           ft["T_world_fragment"][f], str(p))
    return list(out.values())


def _cloud(fr: MapFragment, pyramid, point_features: str) -> dict:
    """The point branch's input for one map fragment (built when needed, then dropped:
    a scene's pyramids together would not fit in memory)."""
    feats = np.ones((len(fr.points), 1), np.float32)
    if point_features == "ones+rgb":
        feats = np.concatenate([feats, fr.colors.astype(np.float32) / 255.0], 1)
    return {"pyramid": build_pyramid(fr.points.astype(np.float32), pyramid), "features": feats}


def overlap_counts(item: dict, frags: list[MapFragment]) -> np.ndarray:
    """(F,) map points of each fragment that the query sees (ground-truth pose, depth
    agreeing within 5 cm)."""
    T_cw = invert_rigid(item["T_world_camera"])
    depth, K = item["depth"], item["K"]
    h, w = depth.shape
    counts = np.zeros(len(frags), np.int64)
    for i, fr in enumerate(frags):
        # transform_points, projection and nearest_pixel written out per coordinate on
        # contiguous columns, the same operations in the same order (the same counts),
        # without the (N, 3) copies: 3x faster on the doc scene's 210 x 126 pairs
        x, y, z = fr.overlap_sample()
        T = T_cw @ fr.T_world_fragment
        cam = []
        for r in range(3):
            c = x * T[r, 0] + y * T[r, 1] + z * T[r, 2]
            c += T[r, 3]
            cam.append(c)
        cx, cy, cz = cam
        front = cz > 1e-6
        if not front.all():
            cx, cy, cz = cx[front], cy[front], cz[front]
        pu = np.floor(cx / cz * K[0, 0] + K[0, 2] + 0.5).astype(np.int64)
        pv = np.floor(cy / cz * K[1, 1] + K[1, 2] + 0.5).astype(np.int64)
        inside = (pu >= 0) & (pu < w) & (pv >= 0) & (pv < h)
        d = depth[pv[inside], pu[inside]]
        counts[i] = int(((d > 0) & (np.abs(d - cz[inside]) < _OVERLAP_DEPTH_M)).sum())
    return counts


def candidates(item: dict, frags: list[MapFragment], k: int) -> list[MapFragment]:
    """The k map fragments the query overlaps most (none without overlap)."""
    counts = overlap_counts(item, frags)
    return [frags[c] for c in np.argsort(-counts, kind="stable")[:k] if counts[c] > 0]


class Retrieval:
    """Map candidates per query: the oracle (ground-truth overlap) or a pairs file."""

    def __init__(self, cfg: LocalizeConfig, frags: list[MapFragment]) -> None:
        self.cfg, self.frags = cfg, frags
        self.ranked: dict[str, list[str]] | None = None
        self.unlisted: list[str] = []
        if cfg.retrieval != ORACLE:
            queries = retrieval.image_names(resolve_shards(list(cfg.queries)))
            database = retrieval.image_names(resolve_shards(list(cfg.map_shards)))
            self.ranked = retrieval.read_pairs(Path(cfg.retrieval), queries, database)
            self.holding = retrieval.fragments_holding(database, frags)
            self.by_key = {f.key: f for f in frags}

    def describe(self) -> str:
        if self.ranked is None:
            return "overlap with the ground-truth pose (oracle retrieval)"
        return (f"the map fragments holding the top {self.cfg.retrieval_top_k} database "
                f"images of {self.cfg.retrieval} (image retrieval)")

    def __call__(self, item: dict) -> list[MapFragment]:
        if self.ranked is None:
            return candidates(item, self.frags, self.cfg.map_fragments)
        if item["image_key"] not in self.ranked:
            self.unlisted.append(item["image_key"])
            return []
        keys: list[str] = []
        for db in self.ranked[item["image_key"]][:self.cfg.retrieval_top_k]:
            keys += [k for k in self.holding[db] if k not in keys]
        return [self.by_key[k] for k in keys]


def localize(cfg: LocalizeConfig) -> dict:
    """Localise every query image; per-scene median errors and 5 cm / 5 deg recall."""
    device = pick_device(cfg.device)
    th = cfg.thresholds
    models, ck, inputs = ([], {}, NetworkInput())
    if cfg.checkpoint is not None:
        models, ck, inputs = load_models(
            cfg.checkpoint, device, th, cfg.keypoints, cfg.precision, cfg.compare_untrained,
            cfg.resize, cfg.keypoint_share)
    pyramid = ModelConfig.from_dict(ck["model_config"]).pyramid() if models else None
    queries = EvalPairs(list(cfg.queries), pyramid, inputs, clouds=False)
    k_map = _map_budget(cfg, queries, bool(models))
    frags = read_map(list(cfg.map_shards), pyramid.first_voxel_m if pyramid else None)
    pick = Retrieval(cfg, frags)  # a bad pairs file fails here, before any features
    reader = ff.FeaturesReader(cfg.features) if cfg.features is not None else None
    fname = f"{reader.method or Path(cfg.features).stem} (features file)" if reader else ""
    missing: list[str] = []
    for fr in progress(frags, len(frags), "map features", unit="fragment"):
        cloud = _cloud(fr, pyramid, inputs.point_features) if models else None
        for name, mf in models:
            feats, _ = mf.fragment({"fragment_key": fr.key, "cloud": cloud,
                                    "shard": fr.shard, "pair": None}, k=k_map)
            fr.feats[name] = _map_keypoints(fr, fr.points[feats.indices], feats.descriptors,
                                            feats.scores, k_map)
        if reader is not None:
            got = reader.fragment(fr.key, len(fr.points))
            if got is None:
                missing.append(fr.key)
            else:
                xyz = fr.points[got.indices] if got.indices is not None else got.xyz
                fr.feats[fname] = _map_keypoints(fr, xyz, got.descriptors, got.scores,
                                                 k_map)
    seen: set[str] = set()
    query_frames: set[tuple[str, str, str, int]] = set()
    rows: dict[str, list[dict]] = defaultdict(list)
    for i in progress(range(len(queries)), len(queries), "localise", unit="pair"):
        item = queries[i]
        if item["image_key"] in seen:
            continue
        if cfg.max_queries is not None and len(seen) >= cfg.max_queries:
            break
        seen.add(item["image_key"])
        query_frames.add(queries.frame_id(i))
        cand = pick(item)
        methods = [(name, mf.image(item, need_depth=False)[0]) for name, mf in models]
        if reader is not None:
            im = reader.image(item["image_key"], item["depth"].shape)
            if im is None:
                missing.append(item["image_key"])
            else:
                methods.append((fname, im))
        for name, im in methods:
            rows[name].append(_localize_one(name, im, cand, item, th, k_map))
        rows[RETRIEVAL].append(_retrieval_pose(cand, item))
    if reader is not None:
        reader.close()
        if missing:
            log.warning("%s: no features for %d images / fragments, e.g. %s", cfg.features,
                        len(missing), missing[0])
    if pick.unlisted:
        log.warning("%s: lists no database image for %d queries (unlocalised), e.g. %s",
                    cfg.retrieval, len(pick.unlisted), pick.unlisted[0])
    overlap = None
    if models:
        trained_on = ck.get("trained_on")
        overlap = None if trained_on is None else TrainingFrames(
            trained_on["shards"]).images_seen(sorted(query_frames))
        if overlap is None or overlap["pairs"]:
            log.warning("%s", overlap_warning(overlap).replace("evaluated pairs",
                                                                "query images"))
    results = {"training_overlap": overlap,
               "retrieval_kind": "oracle (ground-truth overlap)" if cfg.retrieval == ORACLE
               else "image retrieval (pairs file)",
               "checkpoint": None if cfg.checkpoint is None else str(cfg.checkpoint),
               "features": None if cfg.features is None else str(cfg.features),
               "map_fragments": cfg.map_fragments, "map_size": len(frags),
               "retrieval": cfg.retrieval, "retrieval_top_k": cfg.retrieval_top_k,
               "candidates": pick.describe(), "unretrieved_queries": pick.unlisted,
               "keypoints": k_map, "keypoint_share": cfg.keypoint_share,
               "thresholds": asdict(th), "missing": missing,
               "summary": {k: summarize_localization(v, th) for k, v in rows.items()},
               "queries": dict(rows)}
    if cfg.out is not None:
        atomic.write_json(cfg.out, results)
    return results


def _unlocalised(item: dict, cand: list[MapFragment]) -> dict:
    """A query's row before (or without) a pose: infinite errors."""
    return {"scene": item["scene"], "image": item["image_key"],
            "candidates": [c.key for c in cand], "matches": 0,
            "translation_error_m": float("inf"), "rotation_error_deg": float("inf")}


def _localize_one(name: str, im: ff.ImageFeatures, cand: list[MapFragment], item: dict,
                  th: Thresholds, k: int) -> dict:
    row = _unlocalised(item, cand)
    have = [c.feats[name] for c in cand if name in c.feats]
    if not have:
        return row
    keep = top_keypoints(len(im.keypoints), im.scores, k)
    xyz = np.concatenate([h[0] for h in have])
    d3 = np.concatenate([h[1] for h in have])
    m = mutual_nn(torch.from_numpy(np.ascontiguousarray(im.descriptors[keep])),
                  torch.from_numpy(np.ascontiguousarray(d3))).numpy()
    row["matches"] = int(len(m))
    T_cw_est = pnp_pose(xyz[m[:, 1]], im.keypoints[keep][m[:, 0]], item["K"], th) \
        if len(m) else None
    if T_cw_est is not None:
        t, r = pose_errors(T_cw_est, invert_rigid(item["T_world_camera"]))
        row.update(translation_error_m=t, rotation_error_deg=r)
    return row


def _retrieval_pose(cand: list[MapFragment], item: dict) -> dict:
    """The trivial baseline: the pose of the best candidate's first fused frame (the
    fragment frame), as image-retrieval baselines answer with the retrieved image's pose."""
    row = _unlocalised(item, cand[:1])
    if cand:
        t, r = pose_errors(invert_rigid(cand[0].T_world_fragment),
                           invert_rigid(item["T_world_camera"]))
        row.update(translation_error_m=t, rotation_error_deg=r)
    return row


def _map_budget(cfg: LocalizeConfig, queries: EvalPairs, network: bool) -> int:
    """K per query image and map fragment: ``keypoints``, else the share of the first query
    image's pixels (the network's input; a features file's: the shard's image)."""
    if cfg.keypoints is not None or not len(queries):
        return keypoint_budget(cfg.keypoints, cfg.keypoint_share, 1, 1)
    item = queries[0]
    h, w = item["image"].shape[1:] if network else item["depth"].shape
    return keypoint_budget(cfg.keypoints, cfg.keypoint_share, h, w)


def _map_keypoints(fr: MapFragment, xyz: np.ndarray, desc: np.ndarray,
                   scores: np.ndarray | None, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(world positions, descriptors) of a map fragment's best k keypoints, kept once."""
    keep = top_keypoints(len(xyz), scores, k)
    return transform_points(fr.T_world_fragment, xyz[keep]), desc[keep]
