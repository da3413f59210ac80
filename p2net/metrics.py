"""The earlier import path of :mod:`p2net.eval.metrics`, its thresholds
(:mod:`p2net.eval.config`) and K (:mod:`p2net.model.config`) (the parity judge and scripts
import it)."""

from p2net.eval.config import Thresholds  # noqa: F401
from p2net.eval.metrics import pair_metrics, score_features  # noqa: F401
from p2net.model.config import DEFAULT_KEYPOINT_SHARE, keypoint_budget  # noqa: F401
