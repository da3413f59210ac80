"""Our network as a feature extractor: keypoints (hard detection) and descriptors per image
and per fragment, the random-keypoint baseline on the same descriptors, and the loading of
a checkpoint (with its untrained twin) for evaluation and localisation."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from p2data import features as ff
from p2data.errors import InputError
from p2net.data.config import POINT_FEATURES
from p2net.eval.metrics import Thresholds
from p2net.eval.pairs import NetworkInput, cloud_batch, nearest_pixel, to_shard_pixels
from p2net.model.config import DEFAULT_KEYPOINT_SHARE, keypoint_budget
from p2net.model.detection import score_2d, score_3d
from p2net.model.keypoints import detect_2d, detect_3d
from p2net.model.outputs import P2NetOutput
from p2net.model.p2net import ModelConfig, P2Net
from p2net.train.checkpoints import build_model, load_checkpoint


def first_keypoints(feats, n: int):
    """The first n keypoints of Image- or FragmentFeatures (ordered by score)."""
    return dataclasses.replace(feats, **{
        k: v[:n] for k, v in vars(feats).items() if isinstance(v, np.ndarray)})


class ModelFeatures:
    """Our network as a feature extractor for evaluation.

    The pixel branch runs once per image and the point branch once per fragment (pairs
    that share them reuse the result: evaluation items come in shard order, so the last
    one is cached); hard detection on the raw feature maps gives the keypoints (the
    descriptors are the L2-normalised maps). ``image``/``fragment`` also return the dense
    descriptors, from which the random-keypoint baseline draws.

    Args:
        keypoints: K per side; None: ``keypoint_share`` of the network input image's
            pixels (the fragment takes its pair's image's K).
        precision: ``fp32``, or ``bf16`` (autocast; on CPUs with AMX about 3x faster
            convolutions, descriptors within cosine 0.99999 of fp32's).
    """

    def __init__(self, model: P2Net, device: torch.device, th: Thresholds,
                 keypoints: int | None, precision: str = "fp32",
                 keypoint_share: float = DEFAULT_KEYPOINT_SHARE) -> None:
        if precision not in ("fp32", "bf16"):
            raise InputError(f"precision must be fp32 or bf16, got {precision!r}")
        self.model = model.eval().to(device)
        # NHWC convolutions are ~1.35x faster with oneDNN on CPU (bench/eval_bench.py).
        self.model.pixel.to(memory_format=torch.channels_last)
        self.device, self.th, self.precision = device, th, precision
        self.keypoints, self.share = keypoints, keypoint_share
        # the keypoints' spread: the thresholds', else the checkpoint's model's
        cfg = getattr(model, "cfg", None)
        self.nms_2d = th.nms_2d_px if th.nms_2d_px >= 0 else \
            float(getattr(cfg, "nms_2d_px", 0.0))
        self.nms_3d = th.nms_3d_m if th.nms_3d_m >= 0 else float(getattr(cfg, "nms_3d_m", 0.0))
        self.cut_3d = th.min_neighbor_fraction if th.min_neighbor_fraction >= 0 else \
            float(getattr(cfg, "min_neighbor_fraction", 0.0))
        self._image: tuple[str | None, tuple] = (None, ())
        self._fragment: tuple[str | None, tuple] = (None, ())

    def budget(self, item: dict) -> int:
        """K of a pair's image and fragment (the network input's size decides a share)."""
        h, w = item["image"].shape[1:] if "image" in item else item["depth"].shape
        return keypoint_budget(self.keypoints, self.share, h, w)

    def _autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16,
                              enabled=self.precision == "bf16")

    @torch.inference_mode()
    def image(self, item: dict, need_depth: bool = True
              ) -> tuple[ff.ImageFeatures, torch.Tensor, torch.Tensor]:
        """(features with (u, v) in the shard's pixels, (D, h, w) descriptor map, (h, w)
        bool candidate pixels: those whose shard pixel has valid depth, or every pixel
        without ``need_depth`` (localisation: a query is an RGB image). K: :meth:`budget`."""
        if self._image[0] == (item["image_key"], need_depth):
            return self._image[1]
        x = torch.from_numpy(item["image"])[None].to(self.device)
        x = x.contiguous(memory_format=torch.channels_last)
        if self.precision == "bf16":
            # All but the last convolution in bfloat16; the last one, the normalisation and
            # the scores in float32: bfloat16 outputs (8-bit mantissa) would tie
            # neighbouring values and change which pixels are local maxima.
            layers = self.model.pixel.net
            with self._autocast():
                x = layers[:-1](x)
            f2 = layers[-1](x.float())
            out = P2NetOutput(feat_2d=f2, desc_2d=F.normalize(f2, dim=1), score_2d=score_2d(f2))
        else:
            out = self.model.image_outputs(x)
        feat = out.feat_2d[0].float()
        desc = out.desc_2d[0].float()
        # The score that ranks the keypoints: the official test-time one (no max scaling)
        # or the training one (Thresholds.eval_score).
        score = (out.score_2d[0] if self.th.eval_score == "scaled"
                 else score_2d(out.feat_2d.float(), by_max=False)[0]).float()
        h, w = score.shape
        if need_depth:
            v, u = np.mgrid[0:h, 0:w]
            full = nearest_pixel(to_shard_pixels(np.stack([u.ravel(), v.ravel()], 1),
                                                 item["scale"]))
            depth = item["depth"]
            full = np.minimum(full, [depth.shape[1] - 1, depth.shape[0] - 1])
            valid = torch.from_numpy((depth[full[:, 1], full[:, 0]] > 0).reshape(h, w))
        else:
            valid = torch.ones((h, w), dtype=torch.bool)
        kp = detect_2d(feat, score, valid.to(self.device), self.budget(item),
                       self.th.edge_ratio, self.th.border_px, self.nms_2d).cpu()
        feats = ff.ImageFeatures(
            to_shard_pixels(kp.numpy().astype(np.float64), item["scale"]),
            desc[:, kp[:, 1], kp[:, 0]].T.cpu().numpy(), score[kp[:, 1], kp[:, 0]].cpu().numpy())
        self._image = ((item["image_key"], need_depth), (feats, desc, valid))
        self._score_2d = score.cpu()
        self._feat_2d = feat
        return self._image[1]

    @torch.inference_mode()
    def fragment(self, item: dict, k: int | None = None
                 ) -> tuple[ff.FragmentFeatures, torch.Tensor]:
        """(features with point indices, (N, D) descriptors of every point); K: ``k``, else
        the pair's image's (:meth:`budget`)."""
        if self._fragment[0] == item["fragment_key"]:
            return self._fragment[1]
        if item.get("cloud") is None:
            raise RuntimeError(f"{item['shard']} pair {item['pair']}: no cloud for a new "
                               f"fragment (items must come in order)")
        batch = cloud_batch(item["cloud"], self.device)
        with self._autocast():
            out = self.model.point_outputs(batch)
        desc, f3 = out.desc_3d.float(), out.feat_3d.float()
        score = (out.score_3d.float() if self.th.eval_score == "scaled"
                 else score_3d(f3, batch["neighbors"][0], by_max=False))
        kp = detect_3d(f3, score, batch["neighbors"][0],
                       self.budget(item) if k is None else k,
                       self.cut_3d, self.th.rule_3d,
                       shadow=self.th.shadow_3d, fill=self.th.fill_3d,
                       points=batch["points"][0], nms_m=self.nms_3d)
        feats = ff.FragmentFeatures(desc[kp].cpu().numpy(), indices=kp.cpu().numpy(),
                                    scores=score[kp].cpu().numpy())
        self._fragment = (item["fragment_key"], (feats, desc.cpu()))
        self._score_3d = score.cpu()
        self._feat_3d = (f3, batch["neighbors"][0], batch["points"][0])
        return self._fragment[1]

    def random_scores(self, item: dict, rng: np.random.Generator
                      ) -> tuple[ff.ImageFeatures, ff.FragmentFeatures]:
        """The detection rules at random scores: the same candidates, spread and K as the
        detector's, ranked by a uniform random score instead of the learned one; what the
        rules give without the score (a control for the score, beside the uniformly random
        keypoints of :meth:`random`)."""
        _, dmap, valid = self.image(item)
        _, d3 = self.fragment(item)
        s2 = torch.from_numpy(rng.random(self._score_2d.shape)).float().to(self.device)
        kp = detect_2d(self._feat_2d, s2, valid.to(self.device), self.budget(item),
                       self.th.edge_ratio, self.th.border_px, self.nms_2d).cpu()
        im = ff.ImageFeatures(to_shard_pixels(kp.numpy().astype(np.float64), item["scale"]),
                              dmap[:, kp[:, 1], kp[:, 0]].T.cpu().numpy())
        f3, nb, pts = self._feat_3d
        s3 = torch.from_numpy(rng.random(len(f3))).float().to(self.device)
        k3 = detect_3d(f3, s3, nb, self.budget(item), self.cut_3d, self.th.rule_3d,
                       shadow=self.th.shadow_3d, fill=self.th.fill_3d, points=pts,
                       nms_m=self.nms_3d).cpu()
        return im, ff.FragmentFeatures(d3[k3].numpy(), indices=k3.numpy().astype(np.int64))

    def dense_scores(self, item: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """The detection scores that rank the keypoints, everywhere: (h, w) of the pair's
        image (network pixels) and (N,) of its fragment's points."""
        self.image(item)
        self.fragment(item)
        return self._score_2d, self._score_3d

    def random(self, item: dict, n2: int, n3: int, rng: np.random.Generator
               ) -> tuple[ff.ImageFeatures, ff.FragmentFeatures]:
        """The random-keypoint baseline on the same descriptors: as many keypoints per side
        as the detector kept (repeatability and recall depend on the count), uniformly
        among the same candidates (valid-depth pixels, all points)."""
        _, dmap, valid = self.image(item)
        _, d3 = self.fragment(item)
        vv, uu = np.nonzero(valid.numpy())
        r2 = rng.choice(len(uu), size=min(n2, len(uu)), replace=False)
        r3 = rng.choice(len(d3), size=min(n3, len(d3)), replace=False)
        pix = np.stack([uu[r2], vv[r2]], 1)
        im = ff.ImageFeatures(to_shard_pixels(pix.astype(np.float64), item["scale"]),
                              dmap[:, pix[:, 1], pix[:, 0]].T.cpu().numpy())
        return im, ff.FragmentFeatures(d3[r3].numpy(), indices=r3.astype(np.int64))


def load_models(checkpoint: str | Path, device: torch.device, thresholds: Thresholds,
                keypoints: int | None, precision: str = "fp32", compare_untrained: bool = False,
                resize: float | None = None, keypoint_share: float = DEFAULT_KEYPOINT_SHARE
                ) -> tuple[list[tuple[str, ModelFeatures]], dict, NetworkInput]:
    """([(name, extractor)], checkpoint, its network's inputs) of a checkpoint: the trained
    network, and its untrained twin (same seed) with ``compare_untrained``. ``resize``: the
    input scale (None: the one the checkpoint was trained at); ``keypoints`` /
    ``keypoint_share``: K per side (see :class:`ModelFeatures`)."""
    ck = load_checkpoint(Path(checkpoint))
    mcfg = ModelConfig.from_dict(ck["model_config"])
    model = P2Net(mcfg)
    model.load_state_dict(ck["model"])
    models = [("trained", ModelFeatures(model, device, thresholds, keypoints,
                                        precision, keypoint_share))]
    if compare_untrained:
        init = build_model(mcfg, int(ck["config"].get("seed", 0)))
        models.append(("untrained", ModelFeatures(init, device, thresholds,
                                                  keypoints, precision, keypoint_share)))
    data = ck["config"].get("data", {})
    inputs = NetworkInput(
        resize=float(data.get("resize", 1.0)) if resize is None else resize,
        point_features={v: k for k, v in POINT_FEATURES.items()}[mcfg.point_in_channels],
        # checkpoints from before the field were trained on ImageNet statistics
        image_norm=str(data.get("image_norm", "imagenet")))
    return models, ck, inputs
