"""The earlier import path of :mod:`p2net.data.augment`
(the parity judge and scripts import it)."""

from p2net.data.augment import jitter_points, normalise_image  # noqa: F401
