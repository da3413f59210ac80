"""The earlier import path of :mod:`p2net.eval.metrics` and of K (:mod:`p2net.model.keypoints`)
(the parity judge and scripts import it)."""

from p2net.eval.metrics import Thresholds, pair_metrics, score_features  # noqa: F401
from p2net.model.keypoints import DEFAULT_KEYPOINT_SHARE, keypoint_budget  # noqa: F401
