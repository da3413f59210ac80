"""P2-Net evaluation: keypoints, mutual-nearest-neighbour matching and the paper's metrics,
for our network or for any method's features file (p2data.features).

Per pair (full fragment; the network sees the image at the checkpoint's scale, every
metric is computed at the shard's own resolution):
- keypoints (our network): hard detection on the raw feature maps (before L2
  normalisation, as the paper and the official code): in images a pixel is kept when its
  arg-max channel is a 3x3 local maximum and passes the SIFT-like edge test on that
  channel; in fragments a point is kept when a channel is a maximum among its first-level
  radius neighbours (the official rule; ``Thresholds.rule_3d`` ``argmax`` asks for the
  arg-max channel). Then the top K by detection score, K per side being ``keypoints`` or
  a share of the input image's pixels. Image keypoints are restricted to pixels with valid
  registered depth (else they cannot be judged). A random-keypoint baseline draws as many
  pixels / points uniformly on the same descriptor maps. A compared network
  (``--compare-untrained``) keeps at most as many keypoints per side as the trained one
  kept in that pair (its best by score): repeatability and recall grow with the count, so
  only equal budgets compare detectors. The pixel branch runs once per image and the
  point branch once per fragment (pairs that share them reuse the result).
- keypoints (a features file): as written, the top K by score (else the first K); image
  keypoints without valid depth are left out and counted.
- matching and metrics: those of :mod:`p2net.eval.metrics` (its docstring lists them and their
  thresholds, which are arguments and are written with the results).
"""
from __future__ import annotations

import logging
from collections import defaultdict
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from p2data import atomic
from p2data import features as ff
from p2data.progress import progress
from p2net.data.provenance import TrainingFrames, overlap_warning
from p2net.eval.config import EvalConfig
from p2net.eval.extract import first_keypoints, load_models
from p2net.eval.metrics import score_features
from p2net.eval.pairs import EvalPairs, NetworkInput
from p2net.eval.published import draw_chart, published_beside
from p2net.eval.tables import summarize
from p2net.model.config import keypoint_budget
from p2net.model.p2net import ModelConfig
from p2net.train.checkpoints import pick_device

log = logging.getLogger(__name__)


def _as_is(x):
    return x


def evaluate(cfg: EvalConfig) -> dict:
    """Score a checkpoint (and, if asked, its untrained twin) and / or a features file on
    the shards' pairs; writes cfg.out as JSON and cfg.export_features."""
    device = pick_device(cfg.device)
    models, ck, inputs = ([], {}, NetworkInput())
    if cfg.checkpoint is not None:
        models, ck, inputs = load_models(
            cfg.checkpoint, device, cfg.thresholds, cfg.keypoints, cfg.precision,
            cfg.compare_untrained, cfg.resize, cfg.keypoint_share)
    pyramid = ModelConfig.from_dict(ck["model_config"]).pyramid() if models else None
    data = EvalPairs(list(cfg.shards), pyramid, inputs)
    n = len(data) if cfg.max_pairs is None else min(cfg.max_pairs, len(data))
    loader = DataLoader(torch.utils.data.Subset(data, range(n)), batch_size=None,
                        num_workers=cfg.workers, collate_fn=_as_is)
    reader = ff.FeaturesReader(cfg.features) if cfg.features is not None else None
    fname = f"{reader.method or Path(cfg.features).stem} (features file)" if reader else ""
    writer = (ff.FeaturesWriter(cfg.export_features, f"p2net {cfg.checkpoint}")
              if cfg.export_features else None)
    rows: dict[str, list[dict]] = defaultdict(list)
    matches = MatchesWriter(cfg.export_matches) if cfg.export_matches else None
    missing: list[str] = []
    # Each network's random keypoints, and the random scores, draw from their own streams:
    # the trained network's random keypoints are the same draws with and without the
    # untrained one and the random-score control beside it.
    rngs = {name: np.random.default_rng(cfg.seed if i == 0 else [cfg.seed, 1 + i])
            for i, (name, _) in enumerate(models)}
    rng_scores = np.random.default_rng([cfg.seed, 1])
    written: set[str] = set()
    try:
        for item in progress(loader, n, "eval"):
            budget = None
            for name, mf in models:
                im, fr = mf.image(item)[0], mf.fragment(item)[0]
                if budget is None:
                    budget = len(im.keypoints), len(fr.indices)
                else:
                    # Compared networks keep at most the trained one's counts per side
                    # (its best by score): repeatability and recall grow with the count.
                    im, fr = first_keypoints(im, budget[0]), first_keypoints(fr, budget[1])
                k = mf.budget(item)
                sink = {} if matches else None
                rows[name].append(score_features(im, fr, item, cfg.thresholds, k, sink))
                if matches:
                    matches.add(name, item, rows[name][-1], sink)
                if cfg.compare_random_scores and name == "trained":
                    sim, sfr = mf.random_scores(item, rng_scores)
                    sname = f"{name} (rules, random scores)"
                    rows[sname].append(score_features(sim, sfr, item, cfg.thresholds, k))
                rim, rfr = mf.random(item, len(im.keypoints), len(fr.indices), rngs[name])
                rname = f"{name} (random keypoints)"
                sink = {} if matches else None
                rows[rname].append(score_features(rim, rfr, item, cfg.thresholds, k, sink))
                if matches:
                    matches.add(rname, item, rows[rname][-1], sink)
                if writer is not None and name == "trained":
                    for key, write, f in ((item["image_key"], writer.write_image, im),
                                          (item["fragment_key"], writer.write_fragment, fr)):
                        if key not in written:
                            write(key, f)
                            written.add(key)
            if reader is not None:
                got = reader.pair(item["image_key"], item["fragment_key"],
                                  item["depth"].shape, len(item["points"]))
                if got is None:
                    missing.append(item["pair_key"])
                else:
                    k = keypoint_budget(cfg.keypoints, cfg.keypoint_share,
                                        *item["depth"].shape)
                    sink = {} if matches else None
                    rows[fname].append(score_features(*got, item, cfg.thresholds, k, sink))
                    if matches:
                        matches.add(fname, item, rows[fname][-1], sink)
        if writer is not None:
            writer.close()
        if matches is not None:
            matches.close(cfg)
    except BaseException:
        if writer is not None:
            writer.__exit__(RuntimeError, None, None)
        if matches is not None:
            matches.abort()
        raise
    finally:
        if reader is not None:
            _check_missing(reader, missing, n)
            reader.close()
    results = {
        "training_overlap": _training_overlap(ck, data.paths, n) if models else None,
        # the trainer's health verdict (p2net.train.health), when the run ended stalled
        "training_health": ck.get("state", {}).get("health") if models else None,
        "checkpoint": None if cfg.checkpoint is None else str(cfg.checkpoint),
        "features": None if cfg.features is None else str(cfg.features),
        "step": ck.get("state", {}).get("step"), "resize": inputs.resize,
        "image_norm": inputs.image_norm, "precision": cfg.precision,
        "shards": [str(p) for p in data.paths], "keypoints": cfg.keypoints,
        "keypoint_share": cfg.keypoint_share,
        "protocol": {"name": cfg.protocol,
                     "departs": cfg.thresholds.departs_from(cfg.protocol)},
        "thresholds": asdict(cfg.thresholds),
        "budget": _budget_of(ck) if models else None,
        "missing_pairs": missing,
        "summary": {k: summarize(v) for k, v in rows.items()},
        "pairs": dict(rows),
    }
    if cfg.published or cfg.chart is not None:
        results["published"] = published_beside(results)
    if cfg.chart is not None:
        results["chart"] = str(draw_chart(results, cfg.chart))
    if cfg.out is not None:
        atomic.write_json(cfg.out, results)
    return results


def _budget_of(ck: dict) -> str:
    """What the checkpoint's training cost, as far as it records it."""
    conf = ck.get("config") or {}
    state = ck.get("state") or {}
    parts = [f"{state.get('step', '?')} steps"]
    if conf.get("preset"):
        parts.append(f"of --preset {conf['preset']}")
    trained = (ck.get("trained_on") or {}).get("shards")
    if trained:
        parts.append(f"on {len(trained)} shard(s)")
    return " ".join(parts) + " (this checkpoint)"


class MatchesWriter:
    """``--export-matches``: every scored pair's matches and what scoring them needs, in one
    HDF5 file (written whole or not at all): ``/METHOD/N`` (the N-th pair of that method)
    holds ``img_corr_pixels`` (M, 2) (u, v), ``img_corr_points`` (M, 3) camera frame,
    ``pcd_corr_points`` (M, 3) fragment frame and attributes scene, sequence, pair_key, the
    fragment's key (``fragment``, its ``/`` written ``|``), K (3, 3), T_camera_fragment
    (4, 4) and our per-pair IR, FMR and RR (with the RMSE); ``/fragments/KEY`` the
    fragment's points (N, 3). The root's attributes: the protocol and its thresholds
    (JSON)."""

    def __init__(self, path: Path) -> None:
        import h5py

        self.path = Path(path)
        self.tmp = self.path.with_name(self.path.name + ".tmp")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.h5 = h5py.File(self.tmp, "w")
        self.count: dict[str, int] = defaultdict(int)

    def add(self, method: str, item: dict, row: dict, sink: dict) -> None:
        g = self.h5.require_group(method.replace("/", "_")).create_group(
            str(self.count[method]))
        self.count[method] += 1
        for k, v in sink.items():
            g.create_dataset(k, data=v)
        fkey = item["fragment_key"]
        frags = self.h5.require_group("fragments")
        if fkey.replace("/", "|") not in frags:
            frags.create_dataset(fkey.replace("/", "|"), data=item["points"])
        g.attrs.update(scene=item["scene"], sequence=str(item.get("sequence")),
                       pair_key=item["pair_key"], fragment=fkey.replace("/", "|"),
                       K=item["K"], T_camera_fragment=item["T_camera_fragment"],
                       inlier_ratio=row["inlier_ratio"],
                       feature_matching_recall=row["feature_matching_recall"],
                       registration_recall=row["registration_recall"],
                       rmse_m=np.nan if row.get("rmse_m") is None else row["rmse_m"])

    def close(self, cfg: EvalConfig) -> None:
        import json

        self.h5.attrs["protocol"] = cfg.protocol
        self.h5.attrs["thresholds"] = json.dumps(asdict(cfg.thresholds))
        self.h5.close()
        self.tmp.replace(self.path)

    def abort(self) -> None:
        self.h5.close()
        self.tmp.unlink(missing_ok=True)


def _training_overlap(ck: dict, paths: list[Path], n: int) -> dict | None:
    """``{"pairs": N, "of": M}``: evaluated pairs that show a frame the checkpoint trained
    on (None: the checkpoint records no training shards); warns when N > 0."""
    trained_on = ck.get("trained_on")
    if trained_on is None:
        log.warning("%s", overlap_warning(None))
        return None
    overlap = TrainingFrames(trained_on["shards"]).pairs_seen(paths, n)
    if overlap["pairs"]:
        log.warning("%s", overlap_warning(overlap))
    return overlap


def _check_missing(reader: ff.FeaturesReader, missing: list[str], n: int) -> None:
    """Refuse a file that holds none of the pairs; report the pairs it lacks."""
    if n and len(missing) == n:
        held = reader.sample_keys()
        raise ff.FeaturesError(
            f"{reader.path}: holds features for none of the {n} pairs of these shards (e.g. "
            f"pair {missing[0]}); it holds {', '.join(held) if held else 'nothing'}: written "
            f"for other shards? write features for these (keys: docs/format.md)")
    if missing:
        log.warning("%s: no features for %d of %d pairs (left out of its rows; listed in "
                    "the results' missing_pairs), e.g. %s", reader.path, len(missing), n,
                    missing[0])
