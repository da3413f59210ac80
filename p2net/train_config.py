"""The earlier import path of :mod:`p2net.train.config`
(the parity judge and scripts import it)."""

from p2net.train.config import TRAIN_PRESETS, TrainConfig  # noqa: F401
