"""What a shard was made from, as the source holds it now: the lines of its ``input_digest``
(one per frame read, ``Frame.id:source_sha256``) computed again from the frames' files, so a
re-run keeps a shard only when its inputs did not change.

The lines come from the files' bytes where the reader can (``Scene.source_digest``: 7-Scenes,
12-Scenes, a described folder), else from reading the frames. A frame the shard records as
skipped is read again: when it reads now, the inputs changed. ``cross`` shards depend on the
fragments of their pool too (the split's or the sequence's other parts): their digest also
covers the pool's lines (:func:`shard_digest`).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from p2data import build_manifest
from p2data.config import BuildPairsConfig
from p2data.datasets.base import digest_line, frame_digest, frame_id
from p2data.errors import DatasetError
from p2data.stages.build.plan import Unit, unit_chunks
from p2data.stages.build.readers import scene_of

#: Separates a cross shard's own lines from its pool's digest.
POOL = b"candidate fragments:"


def shard_digest(own_lines: list[bytes], pool: str | None) -> str:
    """A shard's ``input_digest``: sha256 over its frames' lines, then (``cross`` pairs) the
    digest of the candidate fragments' frames (:func:`pool_digest`)."""
    h = hashlib.sha256()
    for line in own_lines:
        h.update(line)
    if pool is not None:
        h.update(POOL + pool.encode())
    return h.hexdigest()


def pool_digest(lines_of: list[list[bytes]]) -> str:
    """sha256 over the lines of every unit whose fragments a cross unit may pair with, in
    the build's unit order."""
    h = hashlib.sha256()
    for lines in lines_of:
        for line in lines:
            h.update(line)
    return h.hexdigest()


def pool_of(cfg: BuildPairsConfig, unit: Unit, units: list[Unit]) -> list[Unit]:
    """The units whose fragments a ``cross`` unit draws candidates from: the other units of
    its split (``across_sequences``) or of its sequence, in unit order."""
    if cfg.across_sequences:
        return [u for u in units if u.split == unit.split]
    return [u for u in units if u.sequence == unit.sequence]


def current_lines(cfg: BuildPairsConfig, unit: Unit, skipped: set[int]) -> list[bytes] | str:
    """The digest lines of a unit's frames as the source holds them now, or why they cannot
    match the shard's any more (a string).

    Args:
        skipped: frames the shard records as left out (its ``dropped`` frames).
    """
    scene = scene_of(cfg)
    lines = []
    for _, idx in unit_chunks(cfg, unit):
        for i in idx:
            if i in skipped:
                try:
                    scene.read_frame(unit.sequence, i)
                except DatasetError:
                    continue  # still unreadable: still left out
                return f"frame {i} was left out when it was built and reads now"
            try:
                d = frame_digest(scene, unit.sequence, i)
            except DatasetError as e:
                return f"frame {i} cannot be read now ({e})"
            lines.append(digest_line(frame_id(scene.scene, unit.sequence, i), d))
    return lines


def recorded_roots(cfg: BuildPairsConfig) -> dict[str, str]:
    """Shard path (relative to ``--out``) -> the resolved source root of the build that the
    manifest says wrote it (shards it does not list are absent)."""
    path = Path(cfg.out_dir) / build_manifest.MANIFEST
    if not path.exists():
        return {}
    try:
        doc = build_manifest.read(path)
    except ValueError:
        return {}
    out = {}
    for _, _, entry in build_manifest.builds(doc):
        run = entry.get("run", {})
        root = run.get("root_resolved")
        if root is None and run.get("root") is not None:
            root = str(Path(run["root"]).resolve())
        for s in entry.get("shards", []):
            if root is not None:
                out[s["path"]] = root
    return out
