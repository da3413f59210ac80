"""`p2data build-pairs`: fragments, (image, fragment) pairs and pixel-to-point labels.

Work is split into units, one per shard: a sequence, or a part of ``frames_per_shard``
frames of a long one. Units are independent (``cross`` pairs first fuse every fragment they
may need, in a first parallel pass), so the output does not depend on ``workers``. Each
shard is written under a temporary name and renamed when complete; a re-run keeps shards
that validate and were made with the same config, so an interrupted build resumes.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
import resource
import time
import uuid
from collections import Counter, deque
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from itertools import islice
from multiprocessing import get_context
from pathlib import Path

import cv2
import h5py
import numpy as np
from tqdm import tqdm

import p2data
from p2data import schema
from p2data.config import BuildPairsConfig
from p2data.datasets.base import Frame, Scene, read_frames
from p2data.datasets.registry import open_scene, selected_sequences
from p2data.geometry.fusion import backproject_fuse, plane_normals, tsdf_fuse
from p2data.geometry.transforms import invert_rigid
from p2data.labels import LabelRules, Visible, label_own, label_pair, visible_in
from p2data.stages.locks import output_lock
from p2data.stages.ray_executor import ray_results
from p2data.stages.workers import pin_threads

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "p2data.manifest"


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
        return f"{self.sequence}.h5" if self.n_parts == 1 else \
            f"{self.sequence}-part{self.part:03d}.h5"


@dataclass
class Fragment:
    """A fused fragment (points in its own frame: the first fused depth camera)."""

    sequence: str
    source_frames: tuple[int, int]
    T_world_fragment: np.ndarray
    points: np.ndarray
    colors: np.ndarray
    frame_indices: tuple[int, ...] = ()
    #: (P, 3) unit normals into free space when the fusion gives them (TSDF), or (P, S, 3)
    #: for S estimates of each (a point faces a camera when every estimate does), else
    #: None; used by the labels, not stored.
    normals: np.ndarray | None = None
    #: Visibility of the points in each fused frame's colour camera (no border), as the
    #: colouring computed it; the own pairs' labels start from it. Not sent between
    #: processes (None once the fragment's own labels are made).
    seen: tuple[Visible, ...] | None = None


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


# ---------------------------------------------------------------------------------------
# Pure steps: fragments and labels
# ---------------------------------------------------------------------------------------


def point_colors(seen: list[Visible], frames: list[Frame], n_points: int) -> np.ndarray:
    """Mean colour of each point over the frames whose colour camera sees it (0 if none),
    from each frame's visibility of the points (:func:`p2data.labels.visible_in` with no
    border)."""
    sums = np.zeros((n_points, 3))
    counts = np.zeros(n_points)
    for fr, vis in zip(frames, seen, strict=True):
        col = np.rint(vis.pixel).astype(np.int64)
        sums[vis.index] += fr.color[col[:, 1], col[:, 0]]
        counts[vis.index] += 1
    out = np.zeros((n_points, 3), np.uint8)
    lit = counts > 0
    out[lit] = np.rint(sums[lit] / counts[lit, None]).astype(np.uint8)
    return out


def fuse_fragment(frames: list[Frame], cfg: BuildPairsConfig) -> Fragment:
    """Fuse a chunk of frames into a fragment in the first frame's depth camera."""
    T_world_fragment = frames[0].T_world_depth
    T_fragment_world = invert_rigid(T_world_fragment)
    T_fd = [T_fragment_world @ f.T_world_depth for f in frames]
    normals = None
    if cfg.fragments == "backproject":
        points = backproject_fuse([f.points_depth for f in frames], T_fd, cfg.voxel_size_m,
                                  cfg.depth_max_m)
    else:
        points, normals = tsdf_fuse([f.depth_m for f in frames], frames[0].K_depth, T_fd,
                                    cfg.tsdf_voxel_size_m, cfg.tsdf_trunc_voxels,
                                    cfg.depth_max_m, cfg.voxel_size_m)
        if cfg.plane_normal_radius_m > 0:
            # The TSDF gradient and the local plane: at grazing incidence a gradient tilted
            # by 10 degrees passes points whose pixel lands centimetres away.
            normals = np.stack([normals, plane_normals(points, cfg.plane_normal_radius_m,
                                                       normals)], axis=1)
    points = points.astype(np.float32)
    p64 = points.astype(np.float64)
    rules = LabelRules.from_config(cfg)
    seen = [visible_in(p64, normals, invert_rigid(f.T_world_color) @ T_world_fragment, f, 0.0,
                       rules) for f in frames]
    return Fragment(frames[0].sequence, (frames[0].frame_index, frames[-1].frame_index),
                    T_world_fragment, points, point_colors(seen, frames, len(points)),
                    tuple(f.frame_index for f in frames), normals, tuple(seen))


# ---------------------------------------------------------------------------------------
# Units
# ---------------------------------------------------------------------------------------

_SCENES: dict[tuple, Scene] = {}


def _scene_key(cfg: BuildPairsConfig) -> tuple:
    return (cfg.dataset, str(cfg.root), cfg.scene, cfg.calibration)


def _scene(cfg: BuildPairsConfig) -> Scene:
    """The scene reader of this process (opened once per worker)."""
    key = _scene_key(cfg)
    if key not in _SCENES:
        _SCENES[key] = open_scene(cfg.dataset, cfg.root, cfg.scene, cfg.calibration)
    return _SCENES[key]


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


def plan_units(scene: Scene, cfg: BuildPairsConfig, chosen: list[tuple[str, str]]
               ) -> list[Unit]:
    """Split every chosen (sequence, split) into shard-sized units."""
    units = []
    for seq, split in chosen:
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


def _chunks(scene: Scene, seq: str, start: int, stop: int, step: int):
    present = [i for i in scene.frame_indices(seq) if start <= i < stop]
    for a in range(start, stop, step):
        idx = [i for i in present if a <= i < a + step]
        if idx:
            yield a, idx


def _read_chunk(scene, seq, idx, cfg, dropped, digest):
    frames, skipped = read_frames(scene, seq, idx, cfg.on_error, log)
    for s in skipped:
        dropped["frames"].append(s.to_dict())
    for f in frames:
        digest.update(f"{f.id}:{f.source_sha256}\n".encode())
    return frames


def _new_dropped() -> dict:
    return {"frames": [], "fragments": [], "pairs": []}


def fragments_of_sequence_part(cfg: BuildPairsConfig, seq: str, start: int, stop: int
                               ) -> tuple[list[Fragment], dict]:
    """Fuse the fragments of frames [start, stop) of a sequence (the cross-pairs pass)."""
    scene = _scene(cfg)
    dropped = _new_dropped()
    out = []
    for a, idx in _chunks(scene, seq, start, stop, cfg.frames_per_fragment):
        frames = _read_chunk(scene, seq, idx, cfg, dropped, hashlib.sha256())
        frag = _fragment_or_drop(frames, seq, a, cfg, dropped)
        if frag is not None:
            frag.seen = None  # sent to other processes; their frames are others
            out.append(frag)
    return out, dropped


def _fragment_or_drop(frames, seq, a, cfg, dropped) -> Fragment | None:
    if not frames:
        dropped["fragments"].append({"sequence": seq, "first_frame": a,
                                     "reason": "no_readable_frames"})
        return None
    frag = fuse_fragment(frames, cfg)
    if len(frag.points) < cfg.min_fragment_points:
        dropped["fragments"].append({"sequence": seq, "first_frame": a,
                                     "reason": "too_few_points", "points": len(frag.points)})
        return None
    return frag


def _cheap_overlap(frag: Fragment, frame: Frame, cfg: BuildPairsConfig) -> float:
    """Overlap estimated on at most 512 evenly spaced points (to skip hopeless pairs)."""
    step = max(1, len(frag.points) // 512)
    sub = frag.points[::step].astype(np.float64)
    normals = None if frag.normals is None else frag.normals[::step]
    return len(label_pair(sub, frag.T_world_fragment, frame, LabelRules.from_config(cfg),
                          normals)) / max(1, len(sub))


@dataclass
class PairRecord:
    """One labelled pair as computed by a worker, ready for the shard writer."""

    fragment: tuple[str, int]
    frame_index: int
    K: np.ndarray
    T_world_camera: np.ndarray
    image: np.ndarray
    depth: np.ndarray
    overlap: float
    pixel: np.ndarray
    point: np.ndarray
    depth_residual: np.ndarray
    image_name: str
    timestamp_s: float
    image_encoded: bytes | None
    # (``depth`` holds uint16 in the scene's depth units, as the shard stores it)


@dataclass
class ChunkResult:
    """What one chunk of frames contributes to its shard (a unit of parallel work)."""

    digest_lines: list[bytes] = field(default_factory=list)
    dropped: dict = field(default_factory=_new_dropped)
    pair_drops: Counter = field(default_factory=Counter)
    fragments: dict[tuple[str, int], Fragment] = field(default_factory=dict)
    pairs: list[PairRecord] = field(default_factory=list)
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    peak_rss_mb: float = 0.0

    def add(self, frame: Frame, frag: Fragment, vis: Visible, cfg: BuildPairsConfig) -> None:
        if len(vis) < cfg.min_correspondences:
            self.pair_drops["too_few_correspondences"] += 1
            return
        key = (frag.sequence, frag.source_frames[0])
        self.fragments.setdefault(key, frag)
        self.pairs.append(PairRecord(
            key, frame.frame_index, frame.K_color, frame.T_world_color,
            # the decoded image only where there are no source bytes to store
            frame.color if frame.color_encoded is None else None,
            # in the shard's units already: half the bytes a worker sends the writer
            schema.depth_to_units(frame.depth_color_m, float(_scene(cfg).depth_units_per_m)),
            len(vis) / len(frag.points), vis.pixel.astype(np.float32),
            vis.index.astype(np.int32), vis.depth_residual.astype(np.float32),
            frame.image_name, frame.timestamp_s, frame.color_encoded))


def label_chunk(cfg: BuildPairsConfig, seq: str, a: int, idx: list[int],
                foreign: list[Fragment] | None = None) -> ChunkResult:
    """Read, fuse and label one chunk of frames: ``own`` pairs with the chunk's fragment,
    or ``cross`` pairs with the candidate fragments ``foreign``."""
    t_wall, t_cpu = time.perf_counter(), time.process_time()
    scene = _scene(cfg)
    out = ChunkResult()
    frames, skipped = read_frames(scene, seq, idx, cfg.on_error, log)
    out.dropped["frames"] = [s.to_dict() for s in skipped]
    out.digest_lines = [f"{f.id}:{f.source_sha256}\n".encode() for f in frames]
    if cfg.pairs == "own":
        frag = _fragment_or_drop(frames, seq, a, cfg, out.dropped)
        if frag is None:
            out.pair_drops["fragment_dropped"] += len(frames)
        else:
            for k, fr in enumerate(frames):
                out.add(fr, frag, label_own(frag.seen[k], frag.points, frag.T_world_fragment,
                                            fr, LabelRules.from_config(cfg)), cfg)
            frag.seen = None
    else:
        for fr in frames:
            _cross_pairs(fr, foreign or [], cfg, out)
    out.seconds = time.perf_counter() - t_wall
    out.cpu_seconds = time.process_time() - t_cpu
    out.peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def _cross_pairs(fr: Frame, foreign: list[Fragment], cfg: BuildPairsConfig,
                 out: ChunkResult) -> None:
    scored = []
    for k, frag in enumerate(foreign):
        if frag.sequence == fr.sequence and fr.frame_index in frag.frame_indices:
            continue  # never with a fragment that contains the frame
        if _cheap_overlap(frag, fr, cfg) < 0.5 * cfg.min_overlap:
            continue
        vis = label_pair(frag.points.astype(np.float64), frag.T_world_fragment, fr,
                         LabelRules.from_config(cfg),
                         frag.normals)
        overlap = len(vis) / len(frag.points)
        if overlap < cfg.min_overlap:
            out.pair_drops["low_overlap"] += 1
            continue
        scored.append((-overlap, k, vis))
    scored.sort(key=lambda s: (s[0], s[1]))
    out.pair_drops["over_max_pairs_per_frame"] += max(0, len(scored) - cfg.max_pairs_per_frame)
    if not scored:
        out.pair_drops["no_fragment_overlaps"] += 1
    for _, k, vis in scored[: cfg.max_pairs_per_frame]:
        out.add(fr, foreign[k], vis, cfg)


def unit_chunks(cfg: BuildPairsConfig, unit: Unit) -> list[tuple[int, list[int]]]:
    """(first frame, frame indices) of every chunk of a unit."""
    return list(_chunks(_scene(cfg), unit.sequence, unit.start, unit.stop,
                        cfg.frames_per_fragment))


def run_unit(cfg: BuildPairsConfig, unit: Unit, out_scene: Path,
             foreign: list[Fragment] | None = None) -> UnitResult:
    """Build one shard in this process. ``foreign``: candidate fragments for ``cross``."""
    chunks = (label_chunk(cfg, unit.sequence, a, idx, foreign)
              for a, idx in unit_chunks(cfg, unit))
    return write_shard(cfg, unit, out_scene, chunks)


def write_shard(cfg: BuildPairsConfig, unit: Unit, out_scene: Path,
                chunks: Iterable[ChunkResult]) -> UnitResult:
    """Write a unit's shard from its chunks' results (in chunk order), atomically."""
    scene = _scene(cfg)
    final = out_scene / unit.filename
    tmp = out_scene / f".{unit.filename}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp"
    dropped = _new_dropped()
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
            writer.close()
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
    with schema.open_shard(path) as f:
        a = schema.read_attrs(f)
        if a.get("config") != cfg.data_dict() or list(a.get("frame_range", [])) != [
                unit.start, unit.stop] or a.get("split") != unit.split:
            log.info("%s was made with another config or split; rebuilding it", path)
            return None
        return UnitResult(str(path), unit.sequence, unit.split, unit.part,
                          (unit.start, unit.stop), f["fragments/T_world_fragment"].shape[0],
                          f["pairs/frame"].shape[0], f["corr/point"].shape[0],
                          a["input_digest"], a["dropped"], skipped_existing=True)


# ---------------------------------------------------------------------------------------
# The step
# ---------------------------------------------------------------------------------------


def _pool(workers: int):
    # spawn, not fork: open3d and OpenMP do not survive fork reliably. Each worker runs
    # single-threaded (pin_threads): N workers on N cores, not N x (BLAS + OpenMP) threads.
    return ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                               initializer=pin_threads)


def _map(cfg: BuildPairsConfig, fn, jobs: list[tuple], desc: str, report=None) -> list:
    """Run ``fn(*job)`` for every job, in order of jobs, with a pool when workers > 1.

    ``report(result)``, if given, is a line logged as each job finishes (the progress of a
    build that is not on a terminal, where tqdm draws no bar).
    """
    if not jobs:
        return []
    out = []
    if cfg.executor == "ray":
        results, pool = ray_results(cfg, fn, jobs), None
    elif cfg.workers == 1 or len(jobs) == 1:
        results = (fn(*j) for j in jobs)
        pool = None
    else:
        pool = _pool(min(cfg.workers, len(jobs)))
        results = (f.result() for f in [pool.submit(fn, *j) for j in jobs])
    try:
        for r in tqdm(results, total=len(jobs), desc=desc, disable=None, leave=False):
            out.append(r)
            if report is not None:
                log.info("%s (%d/%d)", report(r), len(out), len(jobs))
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    return out


def _build_by_chunks(cfg: BuildPairsConfig, todo: list[Unit], out_scene: Path
                     ) -> list[UnitResult]:
    """``own`` units on a local pool, with chunks (``frames_per_fragment`` frames) as the
    units of work: the workers label chunks, this process writes each shard as its chunks
    arrive, in order. A shard is a file layout, not the unit of work, so 2 workers stay
    busy on a single 100-frame shard. Same shards as :func:`run_unit`."""
    chunks_of = [unit_chunks(cfg, u) for u in todo]
    jobs = [(todo[k].sequence, a, idx) for k, cs in enumerate(chunks_of) for a, idx in cs]
    pool = _pool(min(cfg.workers, max(1, len(jobs))))
    bar = tqdm(total=len(jobs), desc="chunks", disable=None, leave=False)
    try:
        stream = _ordered(pool, cfg, jobs, window=4 * cfg.workers, bar=bar)
        out = []
        for k, u in enumerate(todo):
            out.append(write_shard(cfg, u, out_scene,
                                   (next(stream) for _ in range(len(chunks_of[k])))))
            log.info("%s (%d/%d)", _report_unit(out[-1]), k + 1, len(todo))
        return out
    finally:
        bar.close()
        pool.shutdown(cancel_futures=True)


def _ordered(pool, cfg: BuildPairsConfig, jobs: list[tuple], window: int, bar) -> Iterator:
    """label_chunk results in the order of jobs, at most ``window`` submitted ahead (so
    memory is bounded however long the build)."""
    pending: deque = deque()
    it = iter(jobs)
    for job in islice(it, window):
        pending.append(pool.submit(label_chunk, cfg, *job))
    while pending:
        fut = pending.popleft()
        job = next(it, None)
        if job is not None:
            pending.append(pool.submit(label_chunk, cfg, *job))
        result = fut.result()
        bar.update()
        yield result


def _report_unit(r: UnitResult) -> str:
    b = r.build or {}
    return (f"{r.path}: {r.n_pairs} pairs, {r.n_correspondences} correspondences in "
            f"{b.get('seconds', 0):.1f} s")


def build_pairs(cfg: BuildPairsConfig) -> list[Path]:
    """Build the shards and manifest described by ``cfg``.

    Returns:
        Paths of all shards of the build (new and kept), then the manifest.

    Raises:
        DatasetError: bad input with ``on_error="fail"``, or no data where ``root`` points.
    """
    t0 = time.time()
    log.info("build-pairs config: %s", json.dumps(cfg.to_dict(), sort_keys=True))
    # A build reads the scene afresh (split files, frames): a reader this process cached
    # for an earlier build may be stale.
    _SCENES.pop(_scene_key(cfg), None)
    scene = _scene(cfg)
    chosen = selected_sequences(scene, cfg.split, cfg.sequences)
    counts = frame_counts(scene, chosen)  # warns about incomplete sequences before the work
    units = plan_units(scene, cfg, chosen)
    out_scene = Path(cfg.out_dir) / cfg.scene
    out_scene.mkdir(parents=True, exist_ok=True)
    # One build per output scene at a time: a second one would delete the first's
    # temporary shards as "left by a killed run".
    with output_lock(out_scene):
        return _build_locked(cfg, scene, counts, units, out_scene, t0)


def _build_locked(cfg: BuildPairsConfig, scene: Scene, counts: list[dict], units: list[Unit],
                  out_scene: Path, t0: float) -> list[Path]:
    for stale in out_scene.glob(".*.tmp"):
        stale.unlink()  # left by a killed run
    results: dict[Unit, UnitResult] = {}
    todo = []
    for u in units:
        r = None if cfg.overwrite else existing_result(out_scene / u.filename, cfg, u)
        if r is None:
            todo.append(u)
        else:
            results[u] = r
    log.info("%d shards to build, %d already complete", len(todo), len(results))

    foreign_by_split: dict[str, list[Fragment]] = {}
    cross_drops = _new_dropped()
    if cfg.pairs == "cross" and todo:
        needed = sorted({u.sequence for u in todo} if not cfg.across_sequences else
                        {u.sequence for u in units if u.split in {t.split for t in todo}})
        jobs = [(cfg, u.sequence, u.start, u.stop) for u in units if u.sequence in needed]
        fused = _map(cfg, fragments_of_sequence_part, jobs, "fragments")
        for (_, seq, _, _), (frags, drops) in zip(jobs, fused, strict=True):
            split = scene.split_of(seq)
            foreign_by_split.setdefault(split, []).extend(frags)
            cross_drops["fragments"].extend(drops["fragments"])

    def candidates(u: Unit) -> list[Fragment] | None:
        if cfg.pairs != "cross":
            return None
        frags = foreign_by_split.get(u.split, [])
        return frags if cfg.across_sequences else [f for f in frags if f.sequence == u.sequence]

    if cfg.executor == "local" and cfg.workers > 1 and cfg.pairs == "own":
        built = _build_by_chunks(cfg, todo, out_scene)
    else:
        built = _map(cfg, run_unit, [(cfg, u, out_scene, candidates(u)) for u in todo],
                     "shards", report=_report_unit)
    results.update(zip(todo, built, strict=True))
    ordered = [results[u] for u in units]
    # The manifest is shared by every scene of --out: builds of other scenes wait their turn.
    with output_lock(Path(cfg.out_dir), ".manifest.lock", wait_s=120):
        manifest = write_manifest(cfg, scene, ordered, cross_drops, counts, time.time() - t0)
    log.info("wrote %d shards (%d pairs, %d correspondences) and %s",
             len(ordered), sum(r.n_pairs for r in ordered),
             sum(r.n_correspondences for r in ordered), manifest)
    return [Path(r.path) for r in ordered] + [manifest]


def _versions() -> dict:
    import open3d as o3d  # only the main process writes the manifest (see tsdf_fuse)

    return {"p2data": p2data.__version__, "python": platform.python_version(),
            "numpy": np.__version__, "open3d": o3d.__version__, "opencv": cv2.__version__,
            "h5py": h5py.__version__}


def write_manifest(cfg: BuildPairsConfig, scene: Scene, results: list[UnitResult],
                   cross_drops: dict, counts: list[dict], seconds: float) -> Path:
    """Write ``<out>/manifest.json`` atomically (shards of other scenes are kept)."""
    out = Path(cfg.out_dir)
    path = out / MANIFEST
    old = {}
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except ValueError:
            old = {}
    digest = hashlib.sha256(scene.split_digest())
    for r in results:
        digest.update(r.input_digest.encode())
    dropped_counts: Counter = Counter()
    items = []
    for r in results:
        for f in r.dropped.get("frames", []):
            dropped_counts[f"frame:{f['problem']}"] += 1
            items.append({"kind": "frame", "shard": Path(r.path).name, **f})
        for f in r.dropped.get("fragments", []):
            dropped_counts[f"fragment:{f['reason']}"] += 1
            items.append({"kind": "fragment", "shard": Path(r.path).name, **f})
        for p in r.dropped.get("pairs", []):
            dropped_counts[f"pair:{p['reason']}"] += p["count"]
    for f in cross_drops.get("fragments", []):
        dropped_counts[f"fragment:{f['reason']}"] += 1
        items.append({"kind": "fragment", "shard": None, **f})
    shards = [{
        "path": os.path.relpath(r.path, out), "sha256": schema.file_sha256(r.path),
        "sequence": r.sequence, "split": r.split, "part": r.part,
        "frame_range": list(r.frame_range), "fragments": r.n_fragments, "pairs": r.n_pairs,
        "correspondences": r.n_correspondences, "input_digest": r.input_digest,
        "build": r.build if not r.skipped_existing else "kept from an earlier build",
    } for r in results]
    scenes = old.get("scenes", {}) if old.get("format") == MANIFEST_FORMAT else {}
    scenes[cfg.scene] = {
        "config": cfg.data_dict(), "run": {k: cfg.to_dict()[k] for k in cfg.RUN_ONLY},
        "dataset": scene.dataset, "source": scene.describe(), "input_digest": digest.hexdigest(),
        "frame_counts": counts,
        "shards": shards,
        "totals": {"shards": len(shards), "fragments": sum(s["fragments"] for s in shards),
                   "pairs": sum(s["pairs"] for s in shards),
                   "correspondences": sum(s["correspondences"] for s in shards)},
        "dropped_counts": dict(sorted(dropped_counts.items())),
        "dropped": items,
        "seconds": round(seconds, 2),
    }
    manifest = {"format": MANIFEST_FORMAT, "format_version": 1,
                "shard_format_version": schema.FORMAT_VERSION,
                "created_with": f"p2data {p2data.__version__}",
                "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "versions": _versions(), "scenes": scenes}
    tmp = path.with_name(f".{MANIFEST}.tmp")
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, path)
    return path
