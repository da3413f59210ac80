"""What every step of one build needs, made once per process and passed down: the build's
config (its split resolved), the scene reader (opened afresh, so a reader of an earlier
build is never stale) and the labelling rules.

The build's own process makes it when the build starts (:func:`open_build`), each worker of
the build's pool as it starts (:func:`init_worker`, the pool's initializer), and a Ray task
on its first job (:func:`context`). Only the jobs' entry points, whose arguments cross
process boundaries (a config pickles, an open reader does not), take the config and ask for
the context; everything below them takes the context.
"""

from __future__ import annotations

from dataclasses import dataclass

from p2data.config import BuildPairsConfig
from p2data.datasets.base import Scene
from p2data.datasets.registry import open_scene
from p2data.labels import LabelRules
from p2data.stages.workers import pin_threads


@dataclass(frozen=True)
class BuildContext:
    """One build in one process.

    Attributes:
        cfg: the build's config (``split`` resolved).
        scene: the scene's reader.
        rules: the labels' rules (:meth:`p2data.labels.LabelRules.from_config`).
    """

    cfg: BuildPairsConfig
    scene: Scene
    rules: LabelRules

    @property
    def depth_units_per_m(self) -> float:
        return float(self.scene.depth_units_per_m)


#: This process's build (one at a time: a build holds its output's lock).
_CURRENT: BuildContext | None = None


def open_scene_of(cfg: BuildPairsConfig) -> Scene:
    """The scene of ``cfg``, opened afresh (split files, frames)."""
    return open_scene(cfg.dataset, cfg.root, cfg.scene, cfg.calibration)


def open_build(cfg: BuildPairsConfig, scene: Scene | None = None) -> BuildContext:
    """This process's context for ``cfg`` (its scene opened afresh unless given)."""
    global _CURRENT
    _CURRENT = BuildContext(cfg, scene if scene is not None else open_scene_of(cfg),
                            LabelRules.from_config(cfg))
    return _CURRENT


def context(cfg: BuildPairsConfig) -> BuildContext:
    """The context of the build ``cfg`` in this process: the one made when the build (or
    this worker) started, or made here on a process's first job (a Ray task's)."""
    if _CURRENT is not None and _CURRENT.cfg == cfg:
        return _CURRENT
    return open_build(cfg)


def init_worker(cfg: BuildPairsConfig) -> None:
    """A build worker's start: single-threaded libraries, then its context."""
    pin_threads()
    open_build(cfg)
