"""Planning a build: frames found vs expected, and the units of work (one per
shard: a sequence, or a part of ``frames_per_shard`` frames of a long one), each cut into
chunks of ``frames_per_fragment`` frames."""

from __future__ import annotations

import logging
from dataclasses import dataclass

from p2data.datasets.base import Scene
from p2data.errors import DatasetError
from p2data.names import relative_name_problem
from p2data.schema.layout import shard_filename
from p2data.stages.pairs.context import BuildContext

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class Unit:
    """One shard's worth of work: frames [start, stop) of a sequence."""

    sequence: str
    split: str
    part: int
    start: int
    stop: int
    n_parts: int

    @property
    def filename(self) -> str:
        return shard_filename(self.sequence, self.part, self.n_parts)


def frame_counts(scene: Scene, chosen: list[tuple[str, str]]) -> list[dict]:
    """Frames found vs expected (manifest or generator record) for each sequence built
    (``chosen``: :func:`selected_sequences`)."""
    out = []
    for seq, split in chosen:
        found, expected = len(scene.frame_indices(seq)), scene.expected_frames(seq)
        if expected is not None and found != expected:
            log.warning("%s/%s: %d frames found, %d expected (see p2data check-dataset)",
                        scene.scene, seq, found, expected)
        out.append({"sequence": seq, "split": split, "frames_found": found,
                    "frames_expected": expected,
                    "complete": expected is None or found == expected})
    return out


def plan_units(ctx: BuildContext, chosen: list[tuple[str, str]]) -> list[Unit]:
    """Split every chosen (sequence, split) into shard-sized units."""
    scene, cfg = ctx.scene, ctx.cfg
    units = []
    for seq, split in chosen:
        problem = relative_name_problem(seq)
        if problem:
            # A sequence names its shard file: refused before anything is written.
            raise DatasetError(scene.describe(), "bad_sequence_name",
                               f"sequence name {seq!r} {problem}, so it cannot name a shard "
                               f"under {cfg.out_dir}/{cfg.scene}",
                               "rename the sequence (a plain folder name) in the source")
        indices = scene.frame_indices(seq)
        # Parts are aligned to multiples of frames_per_shard, so a sequence whose frame
        # numbers start late (12-Scenes numbers frames across its sequences) has no empty
        # leading parts.
        first = indices[0] // cfg.frames_per_shard * cfg.frames_per_shard
        end = indices[-1] + 1
        n_parts = -(-(end - first) // cfg.frames_per_shard)
        for p in range(n_parts):
            a = first + p * cfg.frames_per_shard
            units.append(Unit(seq, split, p, a, min(end, a + cfg.frames_per_shard), n_parts))
    return units


def chunks_in(scene: Scene, seq: str, start: int, stop: int, step: int):
    present = [i for i in scene.frame_indices(seq) if start <= i < stop]
    for a in range(start, stop, step):
        idx = [i for i in present if a <= i < a + step]
        if idx:
            yield a, idx


def unit_chunks(ctx: BuildContext, unit: Unit) -> list[tuple[int, list[int]]]:
    """(first frame, frame indices) of every chunk of a unit."""
    return list(chunks_in(ctx.scene, unit.sequence, unit.start, unit.stop,
                          ctx.cfg.frames_per_fragment))
