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
- matching and metrics: those of :mod:`p2net.metrics` (its docstring lists them and their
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
    missing: list[str] = []
    rng = np.random.default_rng(cfg.seed)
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
                rows[name].append(score_features(im, fr, item, cfg.thresholds, k))
                rim, rfr = mf.random(item, len(im.keypoints), len(fr.indices), rng)
                rows[f"{name} (random keypoints)"].append(
                    score_features(rim, rfr, item, cfg.thresholds, k))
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
                    rows[fname].append(score_features(*got, item, cfg.thresholds, k))
        if writer is not None:
            writer.close()
    except BaseException:
        if writer is not None:
            writer.__exit__(RuntimeError, None, None)
        raise
    finally:
        if reader is not None:
            _check_missing(reader, missing, n)
            reader.close()
    results = {
        "training_overlap": _training_overlap(ck, data.paths, n) if models else None,
        "checkpoint": None if cfg.checkpoint is None else str(cfg.checkpoint),
        "features": None if cfg.features is None else str(cfg.features),
        "step": ck.get("state", {}).get("step"), "resize": inputs.resize,
        "image_norm": inputs.image_norm, "precision": cfg.precision,
        "shards": [str(p) for p in data.paths], "keypoints": cfg.keypoints,
        "keypoint_share": cfg.keypoint_share,
        "thresholds": asdict(cfg.thresholds),
        "missing_pairs": missing,
        "summary": {k: summarize(v) for k, v in rows.items()},
        "pairs": dict(rows),
    }
    if cfg.out is not None:
        atomic.write_json(cfg.out, results)
    return results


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
