"""The scene reader of a process, opened once: by a build in its own process (afresh, so a
reader of an earlier build is never stale) and by each worker of the build's pool as it
starts (the pool's initializer); the steps take it from here, never one per pair."""

from __future__ import annotations

from p2data.config import BuildPairsConfig
from p2data.datasets.base import Scene
from p2data.datasets.registry import open_scene
from p2data.stages.workers import pin_threads

#: (dataset, root, scene, calibration) -> the open reader of this process
_OPEN: dict[tuple, Scene] = {}


def _key(cfg: BuildPairsConfig) -> tuple:
    return (cfg.dataset, str(cfg.root), cfg.scene, cfg.calibration)


def open_for_build(cfg: BuildPairsConfig) -> Scene:
    """Open the scene of ``cfg`` afresh (split files, frames) and keep it for this
    process's steps."""
    _OPEN[_key(cfg)] = scene = open_scene(cfg.dataset, cfg.root, cfg.scene, cfg.calibration)
    return scene


def scene_of(cfg: BuildPairsConfig) -> Scene:
    """The scene reader of this process for ``cfg`` (opened here on first use in a process
    that did not open it: a Ray task's)."""
    return _OPEN.get(_key(cfg)) or open_for_build(cfg)


def init_worker(cfg: BuildPairsConfig) -> None:
    """A build worker's start: single-threaded libraries, then its scene reader."""
    pin_threads()
    open_for_build(cfg)
