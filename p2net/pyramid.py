"""The earlier import path of :mod:`p2net.model.pyramid`
(the parity judge and scripts import it)."""

from p2net.model.pyramid import PyramidConfig, build_pyramid, radius_neighbors  # noqa: F401
