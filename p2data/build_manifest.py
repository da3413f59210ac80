"""The build manifest, ``<out>/manifest.json``: the one module that writes it, reads it and
lists its shards.

A build writes, per scene of ``--out``, the config, the source, frame counts, every shard
(path relative to ``<out>``, sha256, sequence, split, counts) and what was dropped
(:mod:`p2data.stages.build.report` composes the entry). Every ``--shards`` option takes a
manifest; ``p2data inspect --verify`` checks a shard's sha256 against it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

MANIFEST = "manifest.json"
FORMAT = "p2data.manifest"
FORMAT_VERSION = 1


def read(path: str | Path) -> dict:
    """The manifest at ``path``.

    Raises:
        ValueError: not JSON, or not a build manifest (the message names the file).
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text("utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: is not a build manifest (not JSON: {e})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ValueError(f"{path}: is not a build manifest (format is "
                         f"{doc.get('format') if isinstance(doc, dict) else None!r}, expected "
                         f"{FORMAT!r}); pass shards, folders or the manifest.json of a build")
    return doc


def shard_paths(path: str | Path) -> list[Path]:
    """The shards a manifest lists, in its order, where they are: beside it.

    Raises:
        FileNotFoundError: a listed shard is not there (the message names the manifest, the
            shard and where it was looked for).
    """
    return [p for scene in read(path).get("scenes", {}) for p in shard_paths_of(path, scene)]


def shard_paths_of(path: str | Path, scene: str) -> list[Path]:
    """The shards of one scene of a manifest (see :func:`shard_paths`)."""
    path = Path(path)
    out = []
    for entry in [read(path).get("scenes", {}).get(scene, {})]:
        for s in entry.get("shards", []):
            p = path.parent / s["path"]
            if not p.exists():
                raise FileNotFoundError(
                    f"{p}: no such shard; {path} lists {s['path']!r}, which is read relative "
                    f"to the manifest's folder {path.parent}: keep manifest.json beside the "
                    "scene folders it was written with, or pass the shards themselves")
            out.append(p)
    return out


def find_entry(shard: str | Path) -> tuple[Path, dict] | None:
    """(manifest, its entry) of a shard, from manifest.json beside it or one folder up;
    None where neither lists it."""
    shard = Path(shard).resolve()
    for d in (shard.parent, shard.parent.parent):
        m = d / MANIFEST
        if not m.exists():
            continue
        try:
            doc = read(m)
        except ValueError:
            continue
        for scene in doc.get("scenes", {}).values():
            for s in scene.get("shards", []):
                if (d / s["path"]).resolve() == shard:
                    return m, s
    return None


def write(out_dir: str | Path, scene: str, entry: dict, header: dict) -> Path:
    """Write ``<out_dir>/manifest.json`` with ``entry`` as scene ``scene``'s, keeping the
    other scenes of an existing manifest; atomically (a temporary name, then a rename).

    Args:
        header: the top-level fields besides ``format``, ``format_version`` and ``scenes``
            (creator, versions, time).
    """
    path = Path(out_dir) / MANIFEST
    scenes = {}
    if path.exists():
        try:
            scenes = read(path).get("scenes", {})
        except ValueError:
            scenes = {}
    scenes[scene] = entry
    doc = {"format": FORMAT, "format_version": FORMAT_VERSION, **header, "scenes": scenes}
    tmp = path.with_name(f".{MANIFEST}.tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, path)
    return path
