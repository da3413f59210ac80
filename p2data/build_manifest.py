"""The build manifest, ``<out>/manifest.json``: the one module that writes it, reads it and
lists its shards.

A build writes, per scene and ``--split`` of ``--out``, one entry: the config, the source,
frame counts, every shard (path relative to ``<out>``, sha256, sequence, split, counts) and
what was dropped (:mod:`p2data.stages.pairs.manifest_entry` composes the entry). Builds of other
splits of the same scene are kept beside it, so ``--split train`` and then ``--split test``
into one ``--out`` list both; a shard path is listed once, under the build that wrote it
last. Every ``--shards`` option takes a manifest; ``p2data inspect --verify`` checks a
shard's sha256 against it.

Version 1 manifests (one entry per scene, the last build wins) are read as version 2.
"""

from __future__ import annotations

import json
import logging
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

from p2data import atomic
from p2data.errors import InputError, MissingInput

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
FORMAT = "p2data.manifest"
FORMAT_VERSION = 2


def read(path: str | Path) -> dict:
    """The manifest at ``path`` (a version 1 manifest upgraded to version 2's layout:
    ``scenes: {scene: {split: entry}}``).

    Raises:
        InputError: not JSON, or not a build manifest (the message names the file).
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text("utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: is not a build manifest (not JSON: {e})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise InputError(f"{path}: is not a build manifest (format is "
                         f"{doc.get('format') if isinstance(doc, dict) else None!r}, "
                         f"expected {FORMAT!r}); pass shards, folders or the manifest.json "
                         "of a build")
    if doc.get("format_version", 1) == 1:
        doc = {**doc, "format_version": FORMAT_VERSION, "scenes": {
            scene: {entry.get("config", {}).get("split", "all"): entry}
            for scene, entry in doc.get("scenes", {}).items()}}
    elif doc.get("format_version") != FORMAT_VERSION:
        raise InputError(f"{path}: build manifest format_version "
                         f"{doc.get('format_version')}, this p2data reads 1 and "
                         f"{FORMAT_VERSION}: re-run the build with this p2data")
    return doc


def builds(doc: dict) -> Iterator[tuple[str, str, dict]]:
    """(scene, split, entry) of every build a manifest (from :func:`read`) records."""
    for scene, by_split in doc.get("scenes", {}).items():
        for split, entry in by_split.items():
            yield scene, split, entry


def scene_summary(doc: dict, scene: str) -> dict:
    """One entry for a scene, its builds taken together (for reports): the first build's
    config, source and dataset, every build's frame counts, shards and drops, totals and
    drop counts summed; ``splits`` lists the builds' ``--split`` values."""
    entries = list(doc.get("scenes", {}).get(scene, {}).items())
    if not entries:
        return {}
    first = entries[0][1]
    out = {k: first.get(k) for k in ("config", "run", "dataset", "source")}
    out["splits"] = [s for s, _ in entries]
    for key in ("frame_counts", "shards", "dropped"):
        out[key] = [x for _, e in entries for x in e.get(key, [])]
    totals: Counter = Counter()
    drops: Counter = Counter()
    for _, e in entries:
        totals.update(e.get("totals", {}))
        drops.update(e.get("dropped_counts", {}))
    out["totals"], out["dropped_counts"] = dict(totals), dict(sorted(drops.items()))
    out["seconds"] = sum(e.get("seconds", 0) for _, e in entries)
    return out


def shard_paths(path: str | Path) -> list[Path]:
    """The shards a manifest lists, in its order, where they are: beside it.

    Raises:
        FileNotFoundError: a listed shard is not there (the message names the manifest, the
            shard and where it was looked for).
    """
    return [p for scene in read(path).get("scenes", {}) for p in shard_paths_of(path, scene)]


def shard_paths_of(path: str | Path, scene: str) -> list[Path]:
    """The shards of one scene of a manifest, every build of it (see :func:`shard_paths`)."""
    path = Path(path)
    out = []
    for entry in read(path).get("scenes", {}).get(scene, {}).values():
        for s in entry.get("shards", []):
            p = path.parent / s["path"]
            if not p.exists():
                raise MissingInput(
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
        for _, _, entry in builds(doc):
            for s in entry.get("shards", []):
                if (d / s["path"]).resolve() == shard:
                    return m, s
    return None


def write(out_dir: str | Path, scene: str, split: str, entry: dict, header: dict) -> Path:
    """Write ``<out_dir>/manifest.json`` with ``entry`` as the build of (``scene``,
    ``split``), keeping every other build; atomically (a temporary name, then a rename).

    An earlier build of the same scene and split keeps the shards this one did not write
    (other ``--sequences``) when its config is this one's; other builds of the scene lose
    the shards this one rewrote (a path is listed once).

    Args:
        header: the top-level fields besides ``format``, ``format_version`` and ``scenes``
            (creator, versions, time).
    """
    path = Path(out_dir) / MANIFEST
    scenes: dict = {}
    if path.exists():
        try:
            scenes = read(path).get("scenes", {})
        except ValueError:
            log.warning("%s: not a readable manifest; writing a new one", path)
    by_split = scenes.setdefault(scene, {})
    written = {s["path"] for s in entry["shards"]}
    old = by_split.get(split)
    if old is not None:
        entry = _carry_over(path, old, entry, written)
    for other in [k for k in by_split if k != split]:
        kept = [s for s in by_split[other].get("shards", []) if s["path"] not in written]
        if not kept:
            del by_split[other]
        elif len(kept) != len(by_split[other]["shards"]):
            by_split[other] = {**by_split[other], "shards": kept}
    by_split[split] = entry
    doc = {"format": FORMAT, "format_version": FORMAT_VERSION, **header, "scenes": scenes}
    return atomic.write_json(path, doc)


def _carry_over(path: Path, old: dict, entry: dict, written: set[str]) -> dict:
    """``entry`` with the shards of ``old`` (the same scene and split) it did not write,
    where they still exist and were made with the same config."""
    rest = [s for s in old.get("shards", []) if s["path"] not in written
            and (path.parent / s["path"]).exists()]
    if not rest:
        return entry
    if old.get("config") != entry.get("config"):
        log.warning("%s: no longer lists %s: made with another config than this build; "
                    "rebuild them with this one, or build into another --out", path,
                    ", ".join(s["path"] for s in rest))
        return entry
    seqs = {s["sequence"] for s in rest}
    names = {Path(s["path"]).name for s in rest}
    merged = dict(entry)
    merged["shards"] = entry["shards"] + rest
    merged["frame_counts"] = entry.get("frame_counts", []) + [
        c for c in old.get("frame_counts", []) if c["sequence"] in seqs
        and c["sequence"] not in {x["sequence"] for x in entry.get("frame_counts", [])}]
    merged["dropped"] = entry.get("dropped", []) + [
        d for d in old.get("dropped", []) if d.get("shard") in names]
    counts: Counter = Counter(entry.get("dropped_counts", {}))
    for d in merged["dropped"][len(entry.get("dropped", [])):]:
        counts[f"{d['kind']}:{d.get('problem') or d.get('reason')}"] += 1
    merged["dropped_counts"] = dict(sorted(counts.items()))
    merged["totals"] = {"shards": len(merged["shards"]), **{
        k: sum(s[k] for s in merged["shards"])
        for k in ("fragments", "pairs", "correspondences")}}
    return merged
