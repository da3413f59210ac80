"""Keep or rebuild: which complete shards a re-run of build-pairs keeps, all in one place.

A shard is kept when it validates, was made with this config's content fields and split
from this source root (:func:`existing_result`, :func:`other_build`, :func:`source_changed`)
and its inputs did not change: the lines of its ``input_digest`` (one per frame read,
``Frame.id:source_sha256``) computed again from the frames' files (:func:`current_lines`,
:func:`inputs_changed`). A shard of another build (another config or source root) is never
replaced without ``--overwrite`` (:func:`refuse_other_builds`), nor left behind in no
manifest: a build that would leave complete shards in its scene folder that the manifest no
longer lists (another partition or config of the same scene and split, a killed build's
shards it does not rewrite) refuses, or with ``--overwrite`` removes them once its manifest
is written (:func:`unlisted_shards`, :func:`remove_unlisted`).

The lines come from the files' bytes where the reader can (``Scene.source_digest``: 7-Scenes,
12-Scenes, a described folder), else from reading the frames. A frame the shard records as
skipped is read again: when it reads now, the inputs changed. ``cross`` shards depend on the
fragments of their pool too (the split's or the sequence's other parts): their digest also
covers the pool's lines (:func:`shard_digest`).
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from pathlib import Path

import h5py

from p2data import build_manifest, schema
from p2data.config import BuildPairsConfig
from p2data.datasets.base import digest_line, frame_digest, frame_id
from p2data.errors import DatasetError, InputError
from p2data.stages.pairs.context import BuildContext
from p2data.stages.pairs.plan import Unit, unit_chunks
from p2data.stages.pairs.write import UnitResult, shard_digest

log = logging.getLogger(__name__)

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


def current_lines(ctx: BuildContext, unit: Unit, skipped: set[int]) -> list[bytes] | str:
    """The digest lines of a unit's frames as the source holds them now, or why they cannot
    match the shard's any more (a string).

    Args:
        skipped: frames the shard records as left out (its ``dropped`` frames).
    """
    scene = ctx.scene
    lines = []
    for _, idx in unit_chunks(ctx, unit):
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


def _manifest_of(cfg: BuildPairsConfig) -> dict:
    """``--out``'s build manifest as it is before this build writes (empty: none, or not
    readable: :func:`p2data.build_manifest.write` then writes a new one)."""
    path = Path(cfg.out_dir) / build_manifest.MANIFEST
    if not path.exists():
        return {}
    try:
        return build_manifest.read(path)
    except ValueError:
        return {}


def recorded_roots(cfg: BuildPairsConfig) -> dict[str, str]:
    """Shard path (relative to ``--out``) -> the resolved source root of the build that the
    manifest says wrote it (shards it does not list are absent)."""
    out = {}
    for _, _, entry in build_manifest.builds(_manifest_of(cfg)):
        run = entry.get("run", {})
        root = run.get("root_resolved")
        if root is None and run.get("root") is not None:
            root = str(Path(run["root"]).resolve())
        for s in entry.get("shards", []):
            if root is not None:
                out[s["path"]] = root
    return out


def kept_shards(ctx: BuildContext, units: list[Unit], out_scene: Path
                ) -> tuple[dict[Unit, UnitResult], dict[Unit, list[bytes]]]:
    """The complete shards a re-run keeps (same config, split, source root and inputs;
    ``cross`` shards are checked against their pool later) and the current digest lines of
    their units. Says which it rebuilds and why."""
    cfg = ctx.cfg
    if cfg.overwrite:
        return {}, {}
    roots = recorded_roots(cfg)
    kept: dict[Unit, UnitResult] = {}
    lines: dict[Unit, list[bytes]] = {}
    t = time.perf_counter()
    # each existing shard validated once, for both checks
    problems = {u: schema.validate(out_scene / u.filename, full=False) for u in units
                if (out_scene / u.filename).exists()}
    refuse_other_builds(cfg, units, out_scene, roots, problems)
    for u in units:
        path = out_scene / u.filename
        r, why = existing_result(path, cfg, u, roots.get(os.path.relpath(path, cfg.out_dir)),
                                 problems.get(u))
        if r is None:
            if why != "missing":
                log.warning("rebuilding %s: %s", path, why)
            continue
        now = current_lines(ctx, u, skipped_frames(r))
        why = inputs_changed(r, now, None) if cfg.pairs == "own" else \
            (now if isinstance(now, str) else None)
        if why is not None:
            log.warning("rebuilding %s: %s", path, why)
            continue
        kept[u], lines[u] = r, now
    if kept:
        log.info("checked the inputs of %d complete shards in %.1f s", len(kept),
                 time.perf_counter() - t)
    return kept, lines


def refuse_other_builds(cfg: BuildPairsConfig, units: list[Unit], out_scene: Path,
                        roots: dict, problems: dict[Unit, list[str]] | None = None) -> None:
    """Refuse to replace the shards of another build (another config or source root) in
    ``--out`` without ``--overwrite``, as synth and p2net-train refuse; incomplete shards
    (a killed run) and shards whose source changed (frames, split files) are rebuilt.
    ``problems``: the existing shards' quick validation, when the caller has it."""
    others = []
    for u in units:
        path = out_scene / u.filename
        if not path.exists():
            continue
        found = problems[u] if problems is not None and u in problems else \
            schema.validate(path, full=False)
        if not found:
            why = other_build(path, cfg, roots.get(os.path.relpath(path, cfg.out_dir)))
            if why is not None:
                others.append(f"{path}: {why}")
    if others:
        raise InputError(
            f"{len(others)} shard(s) in {out_scene} belong to another build: {others[0]}"
            + (f" (and {len(others) - 1} more)" if len(others) > 1 else "")
            + "; build into another --out (each preset's default is its own folder), or "
              "pass --overwrite to replace them")


def unlisted_shards(cfg: BuildPairsConfig, units: list[Unit], out_scene: Path) -> list[Path]:
    """The complete p2data shards in ``out_scene`` that the manifest will list nowhere once
    this build has written its entry: not this build's units, not listed by another build
    (another split of the scene), not carried over from the earlier build of this scene and
    split (which keeps its shards only when made with this config:
    :func:`p2data.build_manifest.write`). Files that are not p2data shards are left alone."""
    out = Path(cfg.out_dir)
    mine = {u.filename for u in units}
    listed: set[Path] = set()
    for scene, split, entry in build_manifest.builds(_manifest_of(cfg)):
        if scene == cfg.scene and split == cfg.split and entry.get("config") != cfg.data_dict():
            continue  # the entry this build replaces, none of it carried over
        listed.update((out / s["path"]).resolve() for s in entry.get("shards", []))
    return [p for p in sorted(out_scene.glob("*.h5"))
            if not p.name.startswith(".") and p.name not in mine
            and p.resolve() not in listed and _is_shard(p)]


def refuse_unlisted(cfg: BuildPairsConfig, stale: list[Path], out_scene: Path) -> None:
    """Without ``--overwrite``, refuse a build that would leave ``stale``
    (:func:`unlisted_shards`) in its folder, listed by no manifest."""
    if stale and not cfg.overwrite:
        raise InputError(
            f"{len(stale)} shard(s) in {out_scene} would be listed in no manifest after this "
            f"build ({', '.join(p.name for p in stale[:3])}{', ...' if len(stale) > 3 else ''}"
            "): another partition or config of this scene and split, or left by a killed "
            "build; build into another --out, run the build that made them, or pass "
            "--overwrite to replace them (they are removed)")


def remove_unlisted(stale: list[Path], manifest: Path) -> None:
    """Remove the shards an ``--overwrite`` build replaced and its manifest no longer lists
    (after the manifest is written: a kill before leaves them, and a re-run removes them)."""
    for p in stale:
        p.unlink(missing_ok=True)
    if stale:
        log.warning("removed %d shard(s) that %s no longer lists (replaced by this "
                    "--overwrite build): %s", len(stale), manifest,
                    ", ".join(p.name for p in stale))


def _is_shard(path: Path) -> bool:
    """Whether ``path`` opens as a p2data shard (its ``format`` attribute)."""
    try:
        with h5py.File(path, "r") as f:
            fmt = f.attrs.get("format")
    except OSError:
        return False
    return (fmt.decode() if isinstance(fmt, bytes) else fmt) == schema.FORMAT


def existing_result(path: Path, cfg: BuildPairsConfig, unit: Unit,
                    root: str | None = None, problems: list[str] | None = None
                    ) -> tuple[UnitResult | None, str]:
    """The summary of a complete shard made with this config and split from a source root
    that is this build's (``root``: the one the manifest records for it, if any), else
    None; and what was found (the reason to rebuild, or why it is kept). ``problems``: its
    quick validation, when the caller has it.

    Its inputs are not compared here: :func:`inputs_changed` does that.
    """
    if not path.exists():
        return None, "missing"
    if problems is None:
        problems = schema.validate(path, full=False) + schema.manifest_problems(path)
    if problems:
        return None, f"incomplete or invalid ({problems[0]})"
    why = other_build(path, cfg, root) or source_changed(path, unit)
    if why is not None:
        return None, why
    with schema.ShardReader(path) as r:
        a, n = r.attrs, r.sizes()
    return UnitResult(str(path), unit.sequence, unit.split, unit.part, (unit.start, unit.stop),
                      n["fragments"], n["pairs"], n["correspondences"], a["input_digest"],
                      a["dropped"], skipped_existing=True), "complete"


def other_build(path: Path, cfg: BuildPairsConfig, root: str | None = None) -> str | None:
    """How a complete shard's build differs from this one (another config's content
    fields, or another source root), or None. A shard of another build is never replaced
    without ``--overwrite``; a change of the source itself (its frames, its split files)
    is rebuilt, and said."""
    with schema.ShardReader(path) as r:
        a = r.attrs
    stored, want = a.get("config") or {}, cfg.content_dict()
    changed = sorted(k for k in want if stored.get(k) != want[k])
    if changed:
        return "made with another config (" + ", ".join(
            f"{k}: {stored.get(k)!r} there, {want[k]!r} now" for k in changed[:4]) + \
            (", ..." if len(changed) > 4 else "") + ")"
    here = str(Path(cfg.root).resolve())
    if root is not None and root != here:
        return f"made from another source root ({root}, this build reads {here})"
    return None


def source_changed(path: Path, unit: Unit) -> str | None:
    """Why a complete shard of this build no longer fits its unit: the source's frames or
    split changed since (None: it fits)."""
    with schema.ShardReader(path) as r:
        a = r.attrs
    if list(a.get("frame_range", [])) != [unit.start, unit.stop]:
        return (f"made for frames {a.get('frame_range')}, the source now gives this shard "
                f"[{unit.start}, {unit.stop}]")
    if a.get("split") != unit.split:
        return f"made as split {a.get('split')}, the source now says {unit.split}"
    return None


def skipped_frames(result: UnitResult) -> set[int]:
    """Frames a shard records as left out."""
    return {int(f["frame_index"]) for f in result.dropped.get("frames", [])}


def inputs_changed(result: UnitResult, lines: list[bytes] | str, pool: str | None
                   ) -> str | None:
    """Why a kept shard's inputs differ from what it records (None: they do not).

    Args:
        lines: :func:`current_lines` of its unit.
        pool: the digest of its candidate fragments' frames now (``cross`` pairs).
    """
    if isinstance(lines, str):
        return lines
    if shard_digest(lines, pool) != result.input_digest:
        what = "its frames' files or its candidate fragments' frames" if pool is not None \
            else "its frames' files"
        return f"{what} changed since it was built (input digest differs)"
    return None
