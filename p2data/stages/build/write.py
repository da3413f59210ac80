"""Writing a build's shards: one unit's shard from its chunks' results, atomically (a
temporary name, renamed when complete), and the summary of a complete shard a re-run
keeps."""

from __future__ import annotations

import logging
import resource
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import p2data
from p2data import atomic, schema
from p2data.config import BuildPairsConfig
from p2data.errors import WriteError
from p2data.stages.build.chunks import ChunkResult, Fragment, label_chunk, new_dropped
from p2data.stages.build.inputs import shard_digest
from p2data.stages.build.plan import Unit, unit_chunks
from p2data.stages.build.readers import scene_of

log = logging.getLogger(__name__)

@dataclass
class UnitResult:
    """What a unit wrote (or found already written)."""

    path: str
    sequence: str
    split: str
    part: int
    frame_range: tuple[int, int]
    n_fragments: int
    n_pairs: int
    n_correspondences: int
    input_digest: str
    dropped: dict = field(default_factory=dict)
    skipped_existing: bool = False
    #: wall and CPU seconds of the unit, peak RSS (MB) of the process that built it so far
    build: dict | None = None


def run_unit(cfg: BuildPairsConfig, unit: Unit, out_scene: Path,
             foreign: list[Fragment] | None = None, pool: str | None = None) -> UnitResult:
    """Build one shard in this process. ``foreign``: candidate fragments for ``cross``;
    ``pool``: the digest of their frames (:func:`~p2data.stages.build.inputs.pool_digest`)."""
    chunks = (label_chunk(cfg, unit.sequence, a, idx, foreign)
              for a, idx in unit_chunks(cfg, unit))
    return write_shard(cfg, unit, out_scene, chunks, pool)


def write_shard(cfg: BuildPairsConfig, unit: Unit, out_scene: Path,
                chunks: Iterable[ChunkResult], pool: str | None = None) -> UnitResult:
    """Write a unit's shard from its chunks' results (in chunk order), atomically."""
    scene = scene_of(cfg)
    final = out_scene / unit.filename
    tmp = atomic.temporary_path(final)
    dropped = new_dropped()
    lines: list[bytes] = []
    pair_drops: Counter = Counter()
    work = {"seconds": 0.0, "cpu_seconds": 0.0, "peak_rss_mb": 0.0}
    attrs = {
        "dataset": schema.dataset_attr(scene.dataset, scene.known_scene()),
        "scene": cfg.scene, "sequence": unit.sequence, "split": unit.split, "part": unit.part,
        "frame_range": np.array([unit.start, unit.stop], np.int64),
        "config": cfg.data_dict(),
        "created_with": f"p2data {p2data.__version__}",
        "safe_radius_px": float(cfg.safe_radius_px), "safe_radius_m": float(cfg.safe_radius_m),
        "calibration": scene.calibration_dict(),
        "depth_units_per_m": float(scene.depth_units_per_m),
    }
    writer = None
    try:
        writer = schema.ShardWriter(tmp, attrs, (scene.height, scene.width))
        rows: dict[tuple[str, int], int] = {}
        for c in chunks:
            # Only the writing is timed here: the chunk's own work is in its result.
            t0, c0 = time.perf_counter(), time.process_time()
            lines += c.digest_lines
            for k in ("frames", "fragments"):
                dropped[k].extend(c.dropped[k])
            pair_drops.update(c.pair_drops)
            for p in c.pairs:
                if p.fragment not in rows:
                    f = c.fragments[p.fragment]
                    rows[p.fragment] = writer.add_fragment(f.points, f.colors, f.T_world_fragment,
                                                           f.source_frames, f.sequence)
                writer.add_pair(p.frame_index, rows[p.fragment], p.K, p.T_world_camera, p.image,
                                None, p.overlap, p.pixel, p.point, p.depth_residual,
                                p.image_name, p.timestamp_s, p.image_encoded,
                                depth_units=p.depth)
            work["seconds"] += c.seconds + time.perf_counter() - t0
            work["cpu_seconds"] += c.cpu_seconds + time.process_time() - c0
            work["peak_rss_mb"] = max(work["peak_rss_mb"], c.peak_rss_mb)
        dropped["pairs"] = [{"reason": r, "count": c} for r, c in sorted(pair_drops.items())
                            if c]
        writer.set_attr("dropped", dropped)
        input_digest = shard_digest(lines, pool)
        writer.set_attr("input_digest", input_digest)
        n = (writer.n_fragments, writer.n_pairs, writer.n_corr)
        writer.close()
        atomic.commit(tmp, final)
    except OSError as e:
        # h5py's errors (disk full, quota, read-only) do not say which file: name it.
        _discard(writer, tmp)
        raise WriteError(e.errno, f"{final}: the shard could not be written ({e}); the "
                         "complete shards are kept and a re-run resumes from them") from e
    except BaseException:
        _discard(writer, tmp)
        raise
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    build = {"seconds": round(work["seconds"], 3), "cpu_seconds": round(work["cpu_seconds"], 3),
             "peak_rss_mb": round(max(work["peak_rss_mb"], rss), 1)}
    return UnitResult(str(final), unit.sequence, unit.split, unit.part, (unit.start, unit.stop),
                      *n, input_digest, dropped, build=build)


def _discard(writer, tmp: Path) -> None:
    """Close and remove a shard that is not complete (best effort: the disk may be full)."""
    try:
        if writer is not None:
            writer.abandon()
    except Exception:  # noqa: BLE001 - the original error is what the user must see
        log.debug("closing %s failed", tmp, exc_info=True)
    tmp.unlink(missing_ok=True)


def existing_result(path: Path, cfg: BuildPairsConfig, unit: Unit,
                    root: str | None = None) -> tuple[UnitResult | None, str]:
    """The summary of a complete shard made with this config and split from a source root
    that is this build's (``root``: the one the manifest records for it, if any), else
    None; and what was found (the reason to rebuild, or why it is kept).

    Its inputs are not compared here: :func:`inputs_changed` does that.
    """
    if not path.exists():
        return None, "missing"
    problems = schema.validate(path, full=False)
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
        lines: :func:`~p2data.stages.build.inputs.current_lines` of its unit.
        pool: the digest of its candidate fragments' frames now (``cross`` pairs).
    """
    if isinstance(lines, str):
        return lines
    if shard_digest(lines, pool) != result.input_digest:
        what = "its frames' files or its candidate fragments' frames" if pool is not None \
            else "its frames' files"
        return f"{what} changed since it was built (input digest differs)"
    return None
