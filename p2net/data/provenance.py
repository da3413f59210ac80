"""What a network was trained on, and the guards that keep splits apart.

A checkpoint records its training shards (:func:`shard_record`: content hash, source,
split and the frames of its images and fragments). Training refuses test-split shards
(``--allow-test-shards`` overrides it, recorded in config.json) and validation shards that
hold training frames; evaluation and localisation count the evaluated pairs that show a
frame the network trained on (:class:`TrainingFrames`).

A frame is identified by (dataset, scene, sequence, frame index) as the shards record them:
two sources that use the same names for different data cannot be told apart here (their
shards' content hashes, also recorded, can).
"""

from __future__ import annotations

import logging
from collections import defaultdict
from pathlib import Path

import numpy as np

from p2data import schema
from p2data.errors import InputError

log = logging.getLogger(__name__)

#: The flag that lets training (or validation) use test-split shards.
ALLOW_TEST = "--allow-test-shards"


def _ranges(frames: np.ndarray) -> list[list[int]]:
    """Sorted unique frame indices as [first, last + 1) runs."""
    f = np.unique(np.asarray(frames, np.int64))
    if not len(f):
        return []
    cut = np.flatnonzero(np.diff(f) != 1) + 1
    return [[int(r[0]), int(r[-1]) + 1] for r in np.split(f, cut)]


def shard_record(path: str | Path, content_hash: bool = True) -> dict:
    """What a shard holds, for a checkpoint's record: path, content hash, dataset, scene,
    sequence, split, and ``frames``: [first, last + 1) runs of the frames of its images and
    of its fragments, per sequence (cross pairs may use other sequences' fragments)."""
    with schema.ShardReader(path) as r:
        a = r.attrs
        t, f = r.pair_table(), r.fragment_table()
    seq = str(a["sequence"])
    by_seq: dict[str, list[np.ndarray]] = defaultdict(list)
    by_seq[seq].append(t["frame"])
    for s, (first, last) in zip(f["sequence"], f["source_frames"], strict=True):
        by_seq[s].append(np.arange(int(first), int(last) + 1))
    return {"path": str(path),
            "content_hash": schema.content_hash(path) if content_hash else None,
            "dataset": str(a.get("dataset")), "scene": str(a["scene"]), "sequence": seq,
            "split": str(a.get("split")),
            "frames": {s: _ranges(np.concatenate(v)) for s, v in sorted(by_seq.items())}}


def select_training_shards(train: tuple[str, ...], val: tuple[str, ...], allow_test: bool
                           ) -> tuple[list[Path], list[Path]]:
    """(training shards, validation shards) of p2net-train's ``--shards`` / ``--val-shards``.

    A folder or a build manifest among the training shards gives its shards of the train
    (and val) split: its test-split shards are left out (unless ``allow_test``), and so are
    the validation shards, so that ``--shards out/pairs --val-shards
    'out/pairs/chess/seq-06.h5'`` trains on every training sequence but seq-06. Files and
    globs are taken as named (a test-split file is refused by :func:`check_splits`). What
    is left out is logged.
    """
    val_paths = schema.resolve_shards(list(val)) if val else []
    held = {p.resolve() for p in val_paths}
    out: list[Path] = []
    for spec in train:
        found = schema.resolve_shards([spec])
        p = Path(spec)
        if not (p.is_dir() or (p.is_file() and p.name.endswith(".json"))):
            out += found
            continue
        left: dict[str, list[str]] = defaultdict(list)
        for path in found:
            if path.resolve() in held:
                left["validation shards (--val-shards)"].append(path.name)
                continue
            with schema.ShardReader(path) as r:
                split = str(r.attrs.get("split"))
            if not allow_test and split == "test":
                left["test-split shards"].append(path.name)
                continue
            out.append(path)
        for why, names in left.items():
            log.info("%s: %d %s left out of training (%s)", spec, len(names), why,
                     ", ".join(names[:4]) + (", ..." if len(names) > 4 else ""))
    if not out:
        raise InputError(f"no training shards left in {', '.join(train)} once the "
                         f"test-split and validation shards are left out: build the train "
                         f"split (p2data build-pairs --split train)")
    seen, unique = set(), []
    for p in out:
        if p.resolve() not in seen:
            seen.add(p.resolve())
            unique.append(p)
    return unique, val_paths


def check_splits(train: list[dict], val: list[dict], allow_test: bool) -> None:
    """Refuse test-split shards for training or validation (unless ``allow_test``) and
    validation shards that hold training frames.

    Args:
        train, val: :func:`shard_record` s of the training and validation shards.

    Raises:
        InputError: naming every such shard and what to do.
    """
    for role, recs in (("training", train), ("validation", val)):
        test = [r["path"] for r in recs if r["split"] == "test"]
        if test and not allow_test:
            raise InputError(
                f"{len(test)} {role} shard(s) belong to the test split: {', '.join(test)}. "
                f"A score on the test split is only a test score when nothing trained on or "
                f"selected with it; pass {role} shards of the train split (p2data build-pairs "
                f"--split train), or {ALLOW_TEST} to use them anyway (recorded in "
                "config.json)")
        if test:
            log.warning("%s on %d test-split shard(s) (%s): scores on them are not test "
                        "scores", role, len(test), ALLOW_TEST)
    seen = TrainingFrames(train)
    both = [r["path"] for r in val if seen.holds_any(r)]
    if both:
        raise InputError(
            f"validation shards hold frames the training shards hold: {', '.join(both)}; "
            "validate on other frames (another sequence, or frames far from the training "
            "ones)")


class TrainingFrames:
    """The frames of a checkpoint's training shards, to count evaluated pairs that show
    one of them."""

    def __init__(self, records: list[dict]) -> None:
        self.runs: dict[tuple[str, str, str], list[tuple[int, int]]] = defaultdict(list)
        for r in records:
            for seq, runs in r["frames"].items():
                self.runs[(r["dataset"], r["scene"], seq)] += [tuple(x) for x in runs]

    def holds(self, dataset: str, scene: str, sequence: str, first: int, last: int) -> bool:
        """Whether any frame in [first, last] of the sequence was a training frame."""
        return any(a <= last and first < b
                   for a, b in self.runs.get((dataset, scene, sequence), ()))

    def holds_any(self, record: dict) -> bool:
        return any(self.holds(record["dataset"], record["scene"], s, a, b - 1)
                   for s, runs in record["frames"].items() for a, b in runs)

    def pairs_seen(self, paths: list[Path], n: int | None = None) -> dict:
        """``{"pairs": N, "of": M}``: of the first ``n`` pairs of the shards (in order),
        those whose image or fragment shows a training frame."""
        seen = total = 0
        for p in paths:
            with schema.ShardReader(p) as r:
                a, t, f = r.attrs, r.pair_table(), r.fragment_table()
            key = (str(a.get("dataset")), str(a["scene"]))
            for frame, frag in zip(t["frame"], t["fragment"], strict=True):
                if n is not None and total == n:
                    return {"pairs": seen, "of": total}
                total += 1
                first, last = f["source_frames"][frag]
                seen += self.holds(*key, str(a["sequence"]), int(frame), int(frame)) or \
                    self.holds(*key, f["sequence"][frag], int(first), int(last))
        return {"pairs": seen, "of": total}

    def images_seen(self, keys: list[tuple[str, str, str, int]]) -> dict:
        """``{"pairs": N, "of": M}`` over query images ((dataset, scene, sequence, frame))."""
        seen = sum(self.holds(d, sc, sq, f, f) for d, sc, sq, f in keys)
        return {"pairs": int(seen), "of": len(keys)}


def overlap_warning(overlap: dict | None) -> str | None:
    """The table's warning line for a training overlap (None when there is none)."""
    if overlap is None:
        return ("training overlap unknown: the checkpoint records no training shards "
                "(trained before p2net recorded them)")
    if overlap["pairs"]:
        return (f"WARNING: {overlap['pairs']} of {overlap['of']} evaluated pairs show frames "
                "the network trained on: these numbers are not test scores")
    return None


def check_voxel_size(path: str | Path, attrs: dict, first_voxel_m: float,
                     what: str = "the network's first voxel (first_voxel_m)") -> None:
    """Refuse a shard whose fragments were voxelised at another size than the network's
    first pyramid level (KPConv's radii and kernel extents are in those voxels).

    The first remedy keeps the network (rebuild the shards at its size: for the ``cpu``
    recipe's 2.5 cm, ``p2data build-pairs --preset cpu``); the second changes it.
    """
    built = (attrs.get("config") or {}).get("voxel_size_m")
    if built is None:
        raise InputError(f"{path}: its build config records no voxel_size_m; rebuild it with "
                         "p2data build-pairs --overwrite")
    if abs(float(built) - first_voxel_m) > 1e-9:
        rebuild = ("p2data build-pairs --preset cpu (2.5 cm fragments)"
                   if abs(first_voxel_m - 0.025) < 1e-9 else
                   f"p2data build-pairs --voxel-size {first_voxel_m:g}")
        raise InputError(
            f"{path}: fragments were built with voxel_size_m = {float(built):g} m but "
            f"{what} is {first_voxel_m:g} m (KPConv would run at the wrong scale); rebuild "
            f"the shards with `{rebuild}` into another --out, or use a network of their "
            f"size (p2net-train --first-voxel {float(built):g}, which is another recipe than "
            "the preset's)")
