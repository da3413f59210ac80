"""The earlier import path of hard detection (:mod:`p2net.model.keypoints`) and matching
(:mod:`p2net.eval.matching`) (the parity judge and scripts import it)."""

from p2net.eval.matching import mutual_nn  # noqa: F401
from p2net.model.keypoints import candidates_2d, candidates_3d, detect_2d, detect_3d  # noqa: F401
