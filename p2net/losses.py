"""The earlier import path of :mod:`p2net.train.losses`
(the parity judge and scripts import it)."""

from p2net.train.losses import LossConfig, circle_loss, p2_loss  # noqa: F401
