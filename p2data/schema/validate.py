"""Checking a shard against the layout: attributes, presence, dtypes and shapes of every
field, consistent row counts, offsets, index bounds, rigid poses, and (in full) every byte
through HDF5's checksums."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from p2data import build_manifest
from p2data.schema.codecs import decode_image, units_to_pixel
from p2data.schema.content import file_sha256
from p2data.schema.layout import ATTRS, FIELDS, _dtype
from p2data.schema.opening import (
    REBUILD,
    DamagedShard,
    FormatVersionError,
    open_shard,
    read_attrs,
)

#: Files (path, size, mtime) that passed the structural checks in this process.
_SOUND: set[tuple[str, int, int]] = set()


def _key(path: str | Path) -> tuple[str, int, int] | None:
    try:
        st = Path(path).stat()
    except OSError:
        return None
    return str(Path(path).resolve()), st.st_size, st.st_mtime_ns


def check_shard(path: str | Path) -> None:
    """Refuse a damaged shard with one line: :func:`validate` without reading every image
    (once per file version per process; what every reader of shards meets first).

    Raises:
        DamagedShard: the first problem found, how many more, and what to do.
        FileNotFoundError, NotAShard, FormatVersionError: as :func:`open_shard`.
    """
    key = _key(path)
    if key in _SOUND:
        return
    open_shard(path).close()  # what is not a shard at all says so in its own words
    problems = validate(path, full=False) + manifest_problems(path)
    if not problems and key is not None:
        _SOUND.add(key)
    if problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise DamagedShard(f"{path}: damaged shard: {problems[0]}{more}; `p2data inspect "
                           f"--verify` lists every problem; {REBUILD}")


def _rigid_ok(T: np.ndarray, tol: float = 1e-5) -> np.ndarray:
    """(N,) True where T[i] is a rigid transform (N may be 0: a shard without pairs)."""
    if len(T) == 0:
        return np.zeros(0, bool)
    R = T[:, :3, :3]
    with np.errstate(over="ignore", invalid="ignore"):  # a damaged pose: inf, no warning
        dev = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).reshape(len(T), -1).max(axis=1)
        bottom = np.abs(T[:, 3] - [0, 0, 0, 1]).max(axis=1)
        det = np.linalg.det(R)
    return np.isfinite(T).reshape(len(T), -1).all(1) & (dev < tol) & (bottom < tol) & (
        det > 0)


def manifest_problems(path: str | Path) -> list[str]:
    """The shard's bytes against the sha256 its build manifest records (beside it or one
    folder up); empty where none lists it."""
    entry = build_manifest.find_entry(path)
    if entry is None:
        return []
    manifest, s = entry
    sha = file_sha256(path)
    if sha == s["sha256"]:
        return []
    return [f"sha256 {sha[:16]}... differs from {manifest} ({s['sha256'][:16]}...): the file "
            "changed after it was built"]


def validate(path: str | Path, full: bool = True) -> list[str]:
    """Check a shard against this schema; returns the problems found (empty = valid).

    Checks attributes, presence, dtypes and shapes of every field, consistent row counts,
    monotone offsets, index bounds and rigid poses. With ``full`` every dataset is read
    completely, so HDF5's fletcher32 checksums catch flipped bytes in stored data.
    """
    return _validate(path, full)


def _validate(path: str | Path, full: bool) -> list[str]:
    problems: list[str] = []
    try:
        f = open_shard(path)
    except (FormatVersionError, FileNotFoundError) as e:
        return [str(e)]
    with f:
        version = (int(f.attrs["format_version"]), int(f.attrs.get("format_minor", 0)))
        for a in ATTRS:
            if a.in_version(*version) and a.name not in f.attrs:
                problems.append(f"missing root attribute {a.name!r}")
        try:
            attrs = read_attrs(f)
        except (ValueError, UnicodeDecodeError) as e:
            problems.append(f"attributes cannot be decoded: {e}")
            attrs = {}
        sizes: dict[str, int] = {}
        arrays: dict[str, np.ndarray] = {}
        for fld in FIELDS:
            if not fld.in_version(*version):
                continue  # not a field of this shard's version
            if fld.name not in f:
                problems.append(f"missing dataset {fld.name}")
                continue
            ds = f[fld.name]
            want = _dtype(fld)
            if fld.dtype == "str":
                if h5py.check_string_dtype(ds.dtype) is None:
                    problems.append(f"{fld.name}: dtype {ds.dtype}, expected utf-8 string")
            elif ds.dtype != want:
                problems.append(f"{fld.name}: dtype {ds.dtype}, expected {want}")
            sym = fld.shape[0]
            n = ds.shape[0] - (1 if sym.endswith("+1") else 0)
            base = sym.removesuffix("+1")
            if base in sizes and sizes[base] != n:
                problems.append(f"{fld.name}: {ds.shape[0]} rows, inconsistent with {base} = "
                                f"{sizes[base]}")
            sizes.setdefault(base, n)
            tail = ds.shape[1:]
            if len(tail) != len(fld.shape) - 1 or any(
                    s.isdigit() and int(s) != t for s, t in zip(fld.shape[1:], tail, strict=False)):
                problems.append(f"{fld.name}: shape {ds.shape}, expected "
                                f"({', '.join(fld.shape)})")
                continue
            if full or fld.name not in ("pairs/image", "pairs/depth", "pairs/depth_units",
                                        "pairs/image_bytes"):
                try:
                    arrays[fld.name] = ds[()]
                except OSError as e:
                    problems.append(f"{fld.name}: stored data is corrupt ({e})")
            elif len(ds):
                try:
                    ds[0]
                except OSError as e:
                    problems.append(f"{fld.name}: stored data is corrupt ({e})")
        if problems:
            return problems
        if version[0] == 1:
            hw = f["pairs/image"].shape[1:3]
            if hw != f["pairs/depth"].shape[1:3]:
                problems.append("pairs/image and pairs/depth differ in image size")
        else:
            hw = f["pairs/depth_units"].shape[1:3]
            problems += _check_images(f, arrays, sizes, hw, full)
            u = attrs.get("depth_units_per_m")
            if not isinstance(u, float | int) or u <= 0:
                problems.append(f"depth_units_per_m must be a positive number, got {u!r}")
        if version[0] >= 3:
            problems += _check_units(arrays, attrs)
            if problems:
                return problems
        problems += _check_indices(arrays, sizes, hw)
        sr = attrs.get("safe_radius_px")
        if not isinstance(sr, float | int) or sr <= 0:
            problems.append(f"safe_radius_px must be a positive number, got {sr!r}")
        sm = attrs.get("safe_radius_m")
        if not isinstance(sm, float | int) or sm <= 0:
            problems.append(f"safe_radius_m must be a positive number, got {sm!r}")
    return problems


def _check_images(f: h5py.File, a: dict[str, np.ndarray], sizes: dict[str, int],
                  hw: tuple[int, int], full: bool) -> list[str]:
    """Version 2: image offsets cover the bytes; with ``full`` every image decodes to the
    depth's size (the first one otherwise)."""
    off = a["pairs/image_offsets"]
    if len(off) == 0 or off[0] != 0 or off[-1] != sizes["B"] or np.any(np.diff(off) <= 0):
        return [f"pairs/image_offsets must rise strictly from 0 to {sizes['B']}"]
    data = a.get("pairs/image_bytes")
    for n in range(len(off) - 1 if full else min(1, len(off) - 1)):
        try:
            blob = data[off[n]:off[n + 1]] if data is not None else \
                f["pairs/image_bytes"][int(off[n]):int(off[n + 1])]
        except OSError as e:  # the first image reaches into a chunk failing its checksum
            return [f"pairs/image_bytes: stored data is corrupt ({e})"]
        try:
            shape = decode_image(blob, f"pair {n}").shape
        except ValueError as e:
            return [f"pairs/image_bytes: {e}"]
        if shape[:2] != tuple(hw):
            return [f"pairs/image_bytes: pair {n}'s image is {shape[1]}x{shape[0]}, its depth "
                    f"{hw[1]}x{hw[0]}"]
    return []


def _check_units(a: dict[str, np.ndarray], attrs: dict) -> list[str]:
    """Version 3: the label units are positive numbers and image_origin is 0 or 1; the
    pixels are decoded into ``a["corr/pixel"]`` for the index checks."""
    problems = []
    for name in ("pixel_units_per_px", "depth_residual_units_per_m"):
        v = attrs.get(name)
        if not isinstance(v, float | int) or not v > 0:
            problems.append(f"{name} must be a positive number, got {v!r}")
    origin = a["pairs/image_origin"]
    if len(origin) and origin.max() > 1:
        problems.append("pairs/image_origin: values other than 0 and 1")
    if not problems:
        a["corr/pixel"] = units_to_pixel(a["corr/pixel_units"], attrs["pixel_units_per_px"])
    return problems


def _check_indices(a: dict[str, np.ndarray], sizes: dict[str, int],
                   image_hw: tuple[int, int]) -> list[str]:
    problems = []
    for name, total in (("fragments/offsets", sizes["P"]), ("pairs/corr_offsets", sizes["M"])):
        off = a[name]
        if len(off) == 0 or off[0] != 0 or off[-1] != total or np.any(np.diff(off) < 0):
            problems.append(f"{name} must rise monotonically from 0 to {total}")
    if problems:
        return problems
    frag = a["pairs/fragment"]
    if len(frag) and (frag.min() < 0 or frag.max() >= sizes["F"]):
        problems.append(f"pairs/fragment outside [0, {sizes['F']})")
        return problems
    sf = a["fragments/source_frames"]
    if len(sf) and np.any(sf[:, 1] < sf[:, 0]):
        problems.append("fragments/source_frames: last frame before first")
    for name in ("fragments/T_world_fragment", "pairs/T_world_camera"):
        bad = np.nonzero(~_rigid_ok(a[name]))[0]
        if len(bad):
            problems.append(f"{name}: rows {bad[:10].tolist()} are not rigid transforms")
    K = a["pairs/K"]
    if len(K) and not (np.all(K[:, 0, 0] > 0) and np.all(K[:, 1, 1] > 0)):
        problems.append("pairs/K: non-positive focal length")
    # Correspondences: local point index within the pair's fragment, pixel inside the image.
    co = a["pairs/corr_offsets"]
    counts = np.diff(co)
    n_pts = np.diff(a["fragments/offsets"])[frag] if len(frag) else np.zeros(0, np.int64)
    limit = np.repeat(n_pts, counts)
    pt = a["corr/point"]
    if len(pt) and (pt.min() < 0 or np.any(pt >= limit)):
        problems.append("corr/point: index outside its pair's fragment")
    pair_of = np.repeat(np.arange(len(counts)), counts)
    if len(pt):
        key = np.sort(pair_of.astype(np.int64) * (int(limit.max()) + 1) + pt)
        # (a sort and a look at neighbours: np.unique's hashing took ~1 s a 100-pair shard)
        if np.any(key[1:] == key[:-1]):
            problems.append("corr/point: a point appears twice in one pair")
    px = a["corr/pixel"]
    if len(px):
        h, w = image_hw
        if not np.all(np.isfinite(px)) or px.min() < -0.5 or np.any(px[:, 0] >= w - 0.5) or \
                np.any(px[:, 1] >= h - 0.5):
            problems.append("corr/pixel: outside the image")
    ov = a["pairs/overlap"]
    if len(ov) and (np.any(ov < 0) or np.any(ov > 1)):
        problems.append("pairs/overlap outside [0, 1]")
    return problems
