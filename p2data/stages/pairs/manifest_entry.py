"""What a build records: its scene's entry in the build manifest (config, source, frame
counts, every shard with its sha256, what was dropped and why, the versions that made it)."""

from __future__ import annotations

import hashlib
import os
import platform
import time
from collections import Counter
from importlib import metadata
from pathlib import Path

import cv2
import h5py
import numpy as np

import p2data
from p2data import build_manifest, schema
from p2data.config import BuildPairsConfig
from p2data.datasets.base import Scene
from p2data.geometry import kernels
from p2data.stages.pairs.write import UnitResult


def _open3d_version() -> str:
    # From the installed package's metadata: importing open3d only for its version was
    # 0.8 s of every build's main process (back-projection builds never need it).
    for dist in ("open3d", "open3d-cpu"):
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    import open3d as o3d

    return o3d.__version__


def _versions() -> dict:
    return {"p2data": p2data.__version__, "python": platform.python_version(),
            "numpy": np.__version__, "open3d": _open3d_version(), "opencv": cv2.__version__,
            "h5py": h5py.__version__, "numba": kernels.numba_version(),
            "kernels": "numba" if kernels.enabled() else "numpy"}


def write_manifest(cfg: BuildPairsConfig, scene: Scene, results: list[UnitResult],
                   cross_drops: dict, counts: list[dict], seconds: float) -> Path:
    """Write the entry of this build (scene and split) in ``<out>/manifest.json`` (other
    scenes and splits are kept; :mod:`p2data.build_manifest` owns the file)."""
    out = Path(cfg.out_dir)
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
    entry = {
        "config": cfg.data_dict(),
        "run": {**cfg.run_dict(),
                "root_resolved": str(Path(cfg.root).resolve())},
        "dataset": scene.dataset, "source": scene.describe(), "input_digest": digest.hexdigest(),
        "frame_counts": counts,
        "shards": shards,
        "totals": {"shards": len(shards), "fragments": sum(s["fragments"] for s in shards),
                   "pairs": sum(s["pairs"] for s in shards),
                   "pairs_by_sequence": _by_sequence(shards),
                   "correspondences": sum(s["correspondences"] for s in shards)},
        "dropped_counts": dict(sorted(dropped_counts.items())),
        "dropped": items,
        "seconds": round(seconds, 2),
    }
    header = {"shard_format_version": schema.FORMAT_VERSION,
              "created_with": f"p2data {p2data.__version__}",
              "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
              "versions": _versions()}
    return build_manifest.write(out, cfg.scene, cfg.split, entry, header)


def _by_sequence(shards: list[dict]) -> dict[str, int]:
    """Pairs per sequence (RGB-D Scenes v2's benchmark reports each of its test sequences
    as a scene)."""
    out: dict[str, int] = {}
    for s in shards:
        out[s["sequence"]] = out.get(s["sequence"], 0) + s["pairs"]
    return dict(sorted(out.items()))
