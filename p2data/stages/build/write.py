"""Writing a build's shards: one unit's shard from its chunks' results, atomically (a
temporary name, renamed when complete), and the summary of a complete shard a re-run
keeps."""

from __future__ import annotations

import hashlib
import logging
import os
import resource
import time
import uuid
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import p2data
from p2data import schema
from p2data.config import BuildPairsConfig
from p2data.stages.build.chunks import ChunkResult, Fragment, label_chunk, new_dropped
from p2data.stages.build.plan import Unit, build_scene, unit_chunks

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
             foreign: list[Fragment] | None = None) -> UnitResult:
    """Build one shard in this process. ``foreign``: candidate fragments for ``cross``."""
    chunks = (label_chunk(cfg, unit.sequence, a, idx, foreign)
              for a, idx in unit_chunks(cfg, unit))
    return write_shard(cfg, unit, out_scene, chunks)


def write_shard(cfg: BuildPairsConfig, unit: Unit, out_scene: Path,
                chunks: Iterable[ChunkResult]) -> UnitResult:
    """Write a unit's shard from its chunks' results (in chunk order), atomically."""
    scene = build_scene(cfg)
    final = out_scene / unit.filename
    tmp = out_scene / f".{unit.filename}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp"
    dropped = new_dropped()
    digest = hashlib.sha256()
    pair_drops: Counter = Counter()
    work = {"seconds": 0.0, "cpu_seconds": 0.0, "peak_rss_mb": 0.0}
    attrs = {
        "dataset": scene.dataset if scene.known_scene() else f"{scene.dataset}-layout",
        "scene": cfg.scene, "sequence": unit.sequence, "split": unit.split, "part": unit.part,
        "frame_range": np.array([unit.start, unit.stop], np.int64),
        "config": cfg.data_dict(), "seed": cfg.seed,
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
            for line in c.digest_lines:
                digest.update(line)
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
        writer.set_attr("input_digest", digest.hexdigest())
        n = (writer.n_fragments, writer.n_pairs, writer.n_corr)
        writer.close()
        os.replace(tmp, final)
    except OSError as e:
        # h5py's errors (disk full, quota, read-only) do not say which file: name it.
        _discard(writer, tmp)
        raise OSError(e.errno, f"{final}: the shard could not be written ({e}); the "
                      "complete shards are kept and a re-run resumes from them") from e
    except BaseException:
        _discard(writer, tmp)
        raise
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    build = {"seconds": round(work["seconds"], 3), "cpu_seconds": round(work["cpu_seconds"], 3),
             "peak_rss_mb": round(max(work["peak_rss_mb"], rss), 1)}
    return UnitResult(str(final), unit.sequence, unit.split, unit.part, (unit.start, unit.stop),
                      *n, digest.hexdigest(), dropped, build=build)


def _discard(writer, tmp: Path) -> None:
    """Close and remove a shard that is not complete (best effort: the disk may be full)."""
    try:
        if writer is not None:
            writer.abandon()
    except Exception:  # noqa: BLE001 - the original error is what the user must see
        log.debug("closing %s failed", tmp, exc_info=True)
    tmp.unlink(missing_ok=True)


def existing_result(path: Path, cfg: BuildPairsConfig, unit: Unit) -> UnitResult | None:
    """The summary of a complete shard made with this config, else None (rebuild it)."""
    if not path.exists():
        return None
    problems = schema.validate(path, full=False)
    if problems:
        log.warning("%s is incomplete or invalid (%s); rebuilding it", path, problems[0])
        return None
    r = schema.ShardReader(path)
    try:
        a, n = r.attrs, r.sizes()
    finally:
        r.close()
    if a.get("config") != cfg.data_dict() or list(a.get("frame_range", [])) != [
            unit.start, unit.stop] or a.get("split") != unit.split:
        log.info("%s was made with another config or split; rebuilding it", path)
        return None
    return UnitResult(str(path), unit.sequence, unit.split, unit.part, (unit.start, unit.stop),
                      n["fragments"], n["pairs"], n["correspondences"], a["input_digest"],
                      a["dropped"], skipped_existing=True)
