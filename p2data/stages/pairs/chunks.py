"""The work of a build: read a chunk of frames, fuse its fragment and label its pairs
(the labelling rules are :mod:`p2data.labels`). Runs in the worker processes; results
travel to the process that writes the shard."""

from __future__ import annotations

import logging
import resource
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from p2data import schema
from p2data.config import BuildPairsConfig
from p2data.datasets.base import Frame, digest_line, read_frames
from p2data.geometry import kernels
from p2data.geometry.fusion import backproject_fuse, plane_normals, tsdf_fuse
from p2data.geometry.transforms import compose, invert_rigid
from p2data.labels import Visible, label_own, label_pair, visible_in
from p2data.stages.pairs import overlap
from p2data.stages.pairs.context import BuildContext, context
from p2data.stages.pairs.plan import chunks_in

log = logging.getLogger(__name__)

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


def point_colors(seen: list[Visible], frames: list[Frame], n_points: int) -> np.ndarray:
    """Mean colour of each point over the frames whose colour camera sees it (0 if none),
    from each frame's visibility of the points (:func:`p2data.labels.visible_in` with no
    border)."""
    sums = np.zeros((n_points, 3))
    counts = np.zeros(n_points)
    for fr, vis in zip(frames, seen, strict=True):
        if kernels.enabled():
            kernels.color_sums(vis.index, vis.pixel, fr.color, sums, counts)
            continue
        col = np.rint(vis.pixel).astype(np.int64)
        sums[vis.index] += fr.color[col[:, 1], col[:, 0]]
        counts[vis.index] += 1
    out = np.zeros((n_points, 3), np.uint8)
    lit = counts > 0
    out[lit] = np.rint(sums[lit] / counts[lit, None]).astype(np.uint8)
    return out


def fuse_fragment(frames: list[Frame], ctx: BuildContext) -> Fragment:
    """Fuse a chunk of frames into a fragment in the first frame's depth camera."""
    cfg = ctx.cfg
    T_world_fragment = frames[0].T_world_depth
    T_fragment_world = invert_rigid(T_world_fragment)
    T_fd = [compose(T_fragment_world, f.T_world_depth) for f in frames]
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
    seen = [visible_in(p64, normals, compose(invert_rigid(f.T_world_color), T_world_fragment),
                       f, 0.0, ctx.rules) for f in frames]
    return Fragment(frames[0].sequence, (frames[0].frame_index, frames[-1].frame_index),
                    T_world_fragment, points, point_colors(seen, frames, len(points)),
                    tuple(f.frame_index for f in frames), normals, tuple(seen))


def read_chunk(ctx: BuildContext, seq: str, idx: list[int], dropped: dict,
               lines: list[bytes]) -> list[Frame]:
    """The chunk's frames (bad ones recorded in ``dropped``); their digest lines are
    appended to ``lines``."""
    frames, skipped = read_frames(ctx.scene, seq, idx, ctx.cfg.on_error, log)
    for s in skipped:
        dropped["frames"].append(s.to_dict())
    lines += [digest_line(f.id, f.source_sha256) for f in frames]
    return frames


def new_dropped() -> dict:
    return {"frames": [], "fragments": [], "pairs": []}


def fragments_of_sequence_part(cfg: BuildPairsConfig, seq: str, start: int, stop: int
                               ) -> tuple[list[Fragment], dict, list[bytes]]:
    """Fuse the fragments of frames [start, stop) of a sequence (the cross-pairs pass, a
    job): (fragments, what was dropped, the digest lines of the frames read)."""
    ctx = context(cfg)
    dropped = new_dropped()
    out: list[Fragment] = []
    lines: list[bytes] = []
    for a, idx in chunks_in(ctx.scene, seq, start, stop, cfg.frames_per_fragment):
        frames = read_chunk(ctx, seq, idx, dropped, lines)
        frag = fragment_or_drop(frames, seq, a, ctx, dropped)
        if frag is not None:
            frag.seen = None  # sent to other processes; their frames are others
            out.append(frag)
    return out, dropped, lines


def fragment_or_drop(frames: list[Frame], seq: str, a: int, ctx: BuildContext,
                     dropped: dict) -> Fragment | None:
    """The chunk's fragment, or None with the reason recorded in ``dropped``."""
    if not frames:
        dropped["fragments"].append({"sequence": seq, "first_frame": a,
                                     "reason": "no_readable_frames"})
        return None
    frag = fuse_fragment(frames, ctx)
    if len(frag.points) < ctx.cfg.min_fragment_points:
        dropped["fragments"].append({"sequence": seq, "first_frame": a,
                                     "reason": "too_few_points", "points": len(frag.points)})
        return None
    return frag


def cheap_overlap(frag: Fragment, frame: Frame, ctx: BuildContext) -> float:
    """Overlap estimated on at most 512 evenly spaced points (to skip hopeless pairs)."""
    step = max(1, len(frag.points) // 512)
    sub = frag.points[::step].astype(np.float64)
    normals = None if frag.normals is None else frag.normals[::step]
    return len(label_pair(sub, frag.T_world_fragment, frame, ctx.rules,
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
    pixel: np.ndarray  # uint16, pixel_units_per_px a pixel
    point: np.ndarray
    depth_residual: np.ndarray  # int16, residual_units_per_m a metre
    image_name: str
    timestamp_s: float
    image_encoded: bytes | None
    #: the steps the labels were quantised with (the writer checks them against its own)
    pixel_units_per_px: float
    residual_units_per_m: float


@dataclass
class ChunkResult:
    """What one chunk of frames contributes to its shard (a unit of parallel work)."""

    digest_lines: list[bytes] = field(default_factory=list)
    dropped: dict = field(default_factory=new_dropped)
    pair_drops: Counter = field(default_factory=Counter)
    fragments: dict[tuple[str, int], Fragment] = field(default_factory=dict)
    pairs: list[PairRecord] = field(default_factory=list)
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    peak_rss_mb: float = 0.0

    def add(self, frame: Frame, frag: Fragment, vis: Visible, ctx: BuildContext,
            overlap: float | None = None) -> None:
        """Keep a pair (unless it has too few labels), its labels and depth in the shard's
        units: what a worker sends the writer is half the bytes. ``overlap``: the pair's
        (default: labelled points / fragment points)."""
        if len(vis) < ctx.cfg.min_correspondences:
            self.pair_drops["too_few_correspondences"] += 1
            return
        key = (frag.sequence, frag.source_frames[0])
        self.fragments.setdefault(key, frag)
        px_step = schema.pixel_units_per_px(frame.color.shape[:2])
        self.pairs.append(PairRecord(
            key, frame.frame_index, frame.K_color, frame.T_world_color,
            # the decoded image only where there are no source bytes to store
            frame.color if frame.color_encoded is None else None,
            depth_units(frame.depth_color_m, ctx.depth_units_per_m),
            len(vis) / len(frag.points) if overlap is None else overlap,
            schema.pixel_to_units(vis.pixel, px_step),
            vis.index.astype(np.int32),
            schema.residual_to_units(vis.depth_residual, schema.DEPTH_RESIDUAL_UNITS_PER_M),
            frame.image_name, frame.timestamp_s, frame.color_encoded,
            px_step, schema.DEPTH_RESIDUAL_UNITS_PER_M))


def depth_units(depth_m: np.ndarray, units_per_m: float) -> np.ndarray:
    """A pair's depth in the shard's units (:func:`p2data.schema.depth_to_units`; 2 ms a
    640x480 map in numpy, 0.04 ms in the kernel)."""
    if kernels.enabled() and np.ndim(depth_m) == 2:
        return kernels.depth_units(depth_m, units_per_m)
    return schema.depth_to_units(depth_m, units_per_m)


def label_chunk(cfg: BuildPairsConfig, seq: str, a: int, idx: list[int],
                foreign: list[Fragment] | None = None,
                read: tuple[list[Frame], list] | None = None) -> ChunkResult:
    """Read, fuse and label one chunk of frames (a job): ``own`` pairs with the chunk's
    fragment, or ``cross`` pairs with the candidate fragments ``foreign``. ``read``: the
    chunk's frames as :func:`read_frames` returns them, when already read."""
    # this thread's CPU: the shard's writer thread may be compressing the chunk before
    t_wall, t_cpu = time.perf_counter(), time.thread_time()
    ctx = context(cfg)
    out = ChunkResult()
    frames, skipped = read if read is not None else read_frames(ctx.scene, seq, idx,
                                                                cfg.on_error, log)
    out.dropped["frames"] = [s.to_dict() for s in skipped]
    out.digest_lines = [digest_line(f.id, f.source_sha256) for f in frames]
    if cfg.pairs == "own":
        frag = fragment_or_drop(frames, seq, a, ctx, out.dropped)
        if frag is None:
            out.pair_drops["fragment_dropped"] += len(frames)
        else:
            for k, fr in enumerate(frames):
                if fr.frame_index % cfg.image_stride:
                    continue
                out.add(fr, frag, label_own(frag.seen[k], frag.points, frag.T_world_fragment,
                                            fr, ctx.rules), ctx)
            frag.seen = None
    else:
        trees: dict[int, tuple[np.ndarray, cKDTree]] = {}
        for fr in frames:
            if fr.frame_index % cfg.image_stride == 0:
                cross_pairs(fr, foreign or [], ctx, out, trees)
    out.seconds = time.perf_counter() - t_wall
    out.cpu_seconds = time.thread_time() - t_cpu
    out.peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def overlap_voxel(cfg: BuildPairsConfig) -> float:
    """The voxel a geometric overlap is counted at (``--overlap-voxel``, default the
    build's ``--voxel-size``)."""
    return cfg.voxel_size_m if cfg.overlap_voxel_m is None else cfg.overlap_voxel_m


#: Chunks read (decoded, back-projected, registered) ahead of the one being labelled: two
#: even out chunks that take the reader longer (a 5-frame 640x480 chunk holds ~50 MB).
READ_AHEAD = 2


def labelled_chunks(ctx: BuildContext, seq: str, todo: list[tuple[int, list[int]]],
                    foreign: list[Fragment] | None = None, threaded: bool = True):
    """:func:`label_chunk` over a unit's chunks, in order (:func:`labelled_items`)."""
    return labelled_items(ctx, [(seq, a, idx, foreign) for a, idx in todo], threaded)


def labelled_items(ctx: BuildContext, items: list[tuple[str, int, list[int], list | None]],
                   threaded: bool = True):
    """:func:`label_chunk` over chunks ``(sequence, first frame, frame indices, foreign)``,
    in order (of one unit or of several); with ``threaded`` the next chunks' frames are
    read (decoded, registered: OpenCV and the kernels run without the GIL) in a thread
    while this one is labelled, across units too. The frames are the same either way:
    only that thread reads the scene while the chunks are labelled."""
    cfg = ctx.cfg
    if not threaded:
        for seq, a, idx, foreign in items:
            yield label_chunk(cfg, seq, a, idx, foreign)
        return
    with ThreadPoolExecutor(1, thread_name_prefix="frame-reader") as reader:
        def read(k: int):
            return reader.submit(read_registered, ctx, items[k][0], items[k][2]) \
                if k < len(items) else None

        ahead = [read(k) for k in range(READ_AHEAD)]
        for k, (seq, a, idx, foreign) in enumerate(items):
            frames = ahead.pop(0).result()
            ahead.append(read(k + READ_AHEAD))
            yield label_chunk(cfg, seq, a, idx, foreign, frames)


def read_registered(ctx: BuildContext, seq: str, idx: list[int]) -> tuple[list[Frame], list]:
    """:func:`read_frames`, then each frame's back-projection and registered depth made
    (the lazy properties the labelling reads first), off the labelling thread. A frame
    whose registration fails is left to fail where it always has: in the labelling."""
    frames, skipped = read_frames(ctx.scene, seq, idx, ctx.cfg.on_error, log)
    fused = ctx.cfg.pairs == "own" and ctx.cfg.fragments == "backproject"
    for f in frames:
        try:
            if fused:
                f.points_depth  # noqa: B018 - cached on the frame
            f.depth_color_m  # noqa: B018 - cached on the frame
        except Exception:  # noqa: BLE001 - recomputed (and raised) by the labelling
            log.debug("registering frame %s ahead failed", f.id, exc_info=True)
    return frames, skipped


def label_frag(frag: Fragment, fr: Frame, ctx: BuildContext) -> Visible:
    """The labels of a (fragment, frame) cross pair."""
    return label_pair(frag.points.astype(np.float64), frag.T_world_fragment, fr, ctx.rules,
                      frag.normals)


def cross_pairs(fr: Frame, foreign: list[Fragment], ctx: BuildContext,
                out: ChunkResult,
                trees: dict[int, tuple[np.ndarray, cKDTree]] | None = None) -> None:
    """The ``cross`` pairs of one frame: the candidate fragments that overlap it most
    (``trees``: each fragment's points as a geometric overlap counts them, with their
    KD-tree, filled as they are made; p2data.stages.pairs.overlap)."""
    cfg = ctx.cfg
    trees = {} if trees is None else trees
    geometric = cfg.overlap in overlap.GEOMETRIC
    voxel = overlap_voxel(cfg)
    if geometric:
        img = overlap.image_points(fr.depth_color_m, fr.K_color, voxel, ctx.depth_units_per_m)
        img_tree = cKDTree(img) if cfg.overlap != "image" and len(img) else None
    scored = []
    for k, frag in enumerate(foreign):
        own = frag.sequence == fr.sequence and fr.frame_index in frag.frame_indices
        if own and not cfg.pair_own_fragment:
            continue  # never with a fragment that contains the frame
        if cfg.max_frame_gap and (frag.sequence != fr.sequence or overlap.frame_gap(
                fr.frame_index, frag.frame_indices) > cfg.max_frame_gap):
            out.pair_drops["over_max_frame_gap"] += 1
            continue
        vis = None
        if geometric:  # known before labelling: only the pairs kept are labelled
            if k not in trees:
                pts = overlap.fragment_cloud(frag.points, cfg.voxel_size_m, voxel)
                trees[k] = (pts, cKDTree(pts))
            pts, tree = trees[k]
            value = overlap.shares(pts, tree, frag.T_world_fragment, img, img_tree,
                                   fr.T_world_color, cfg.overlap_radius_m,
                                   fragment_side=cfg.overlap != "image").overlap(cfg.overlap)
        elif cheap_overlap(frag, fr, ctx) < 0.5 * cfg.min_overlap:
            continue
        else:
            vis = label_frag(frag, fr, ctx)
            value = len(vis) / len(frag.points)
        if value < cfg.min_overlap:
            out.pair_drops["low_overlap"] += 1
            continue
        scored.append((-value, k, vis))
    scored.sort(key=lambda s: (s[0], s[1]))
    out.pair_drops["over_max_pairs_per_frame"] += max(0, len(scored) - cfg.max_pairs_per_frame)
    if not scored:
        out.pair_drops["no_fragment_overlaps"] += 1
    for neg, k, vis in scored[: cfg.max_pairs_per_frame]:
        vis = vis if vis is not None else label_frag(foreign[k], fr, ctx)
        out.add(fr, foreign[k], vis, ctx, overlap=-neg)
