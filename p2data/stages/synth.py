"""`p2data synth`: write a synthetic scene in the exact 7-Scenes layout.

Output (``<out>/<scene>/``)::

    seq-01/frame-000000.color.png   RGB from the 525 colour camera
    seq-01/frame-000000.depth.png   uint16 mm from the 585 depth camera (0 / 65535 invalid)
    seq-01/frame-000000.pose.txt    depth camera-to-world, tab separated, CRLF
    TrainSplit.txt, TestSplit.txt   "sequenceN" lines, CRLF
    mesh.ply                        ground-truth mesh (world frame)
    synth.json                      config, calibration and the true poses of both cameras

The scene is first written to a temporary sibling folder and renamed when complete, so an
interrupted run never leaves a half scene under the final name.
"""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
from tqdm import tqdm

import p2data
from p2data.config import SynthConfig
from p2data.datasets.manifest import load_manifest, sequence_name
from p2data.datasets.sevenscenes import SYNTH_INFO
from p2data.synthetic import build_scene, render_frame, trajectory

log = logging.getLogger(__name__)


def format_pose(T: np.ndarray) -> str:
    """A 4x4 matrix in the 7-Scenes pose-file style (tabs, trailing tab, CRLF)."""
    return "".join("".join(f"{x:.9e}\t" for x in row) + "\r\n" for row in T)


def _write_png(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img):
        raise OSError(f"{path}: OpenCV could not write the image (disk full or read-only?)")


def synth_scene(cfg: SynthConfig) -> list[Path]:
    """Generate the scene described by ``cfg``.

    Re-running with the same config returns the existing files untouched; a different
    config needs ``overwrite=True``.

    Returns:
        Every file of the scene, sorted.

    Raises:
        FileExistsError: the scene exists with another config and ``overwrite`` is False.
    """
    out = Path(cfg.out_dir)
    final = out / cfg.scene
    record = {k: v for k, v in cfg.to_dict().items() if k not in ("out_dir", "overwrite")}
    if final.exists():
        try:
            old = json.loads((final / SYNTH_INFO).read_text())["config"]
        except (OSError, ValueError, KeyError):
            old = None
        if old == record and not cfg.overwrite:
            log.info("%s already holds this synthetic scene; nothing to do", final)
            return sorted(p for p in final.rglob("*") if p.is_file())
        if not cfg.overwrite:
            raise FileExistsError(
                f"{final}: exists and was not made with this config; pass --overwrite to "
                "replace it or choose another --out/--scene"
            )
    manifest = load_manifest()
    cal = manifest.calibration("registered")
    rng = np.random.default_rng(cfg.seed)
    scene = build_scene(rng, n_objects=cfg.n_objects, n_clutter=cfg.n_clutter)
    rc = scene.raycasting_scene()
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{cfg.scene}.tmp-", dir=out))
    try:
        n_train = cfg.sequences - cfg.test_sequences
        seq_names = [sequence_name(i + 1) for i in range(cfg.sequences)]
        start = rng.uniform(0, 2 * np.pi)
        sequences = {}
        for s, seq in enumerate(seq_names):
            # Neighbouring start angles so sequences see overlapping parts of the room.
            poses = trajectory(scene, np.random.default_rng([cfg.seed, s]), cfg.frames,
                               start + 0.5 * s, step_m=cfg.step_m)
            (tmp / seq).mkdir()
            T_world_color = []
            for i in tqdm(range(cfg.frames), desc=f"synth {cfg.scene}/{seq}", leave=False,
                          disable=None):
                f = render_frame(scene, rc, poses[i], cal.K_depth, cal.K_color,
                                 cal.T_color_depth, np.random.default_rng([cfg.seed, s, i]),
                                 manifest.height, manifest.width, cfg.depth_noise_sigma_m)
                name = tmp / seq / f"frame-{i:06d}"
                _write_png(name.with_suffix(".color.png"),
                           cv2.cvtColor(f.color_rgb, cv2.COLOR_RGB2BGR))
                _write_png(name.with_suffix(".depth.png"), f.depth_mm)
                name.with_suffix(".pose.txt").write_bytes(format_pose(poses[i]).encode())
                T_world_color.append(f.T_world_color.tolist())
            sequences[seq] = {
                "split": "train" if s < n_train else "test",
                "T_world_depth": poses.tolist(),
                "T_world_color": T_world_color,
            }
        for split, sel in (("Train", seq_names[:n_train]), ("Test", seq_names[n_train:])):
            text = "".join(f"sequence{int(n[4:])}\r\n" for n in sel)
            (tmp / f"{split}Split.txt").write_bytes(text.encode())
        mesh_ok = o3d.io.write_triangle_mesh(str(tmp / "mesh.ply"), scene.to_legacy_mesh(),
                                             write_ascii=False)
        if not mesh_ok:
            raise OSError(f"{tmp / 'mesh.ply'}: open3d could not write the mesh")
        info = {
            "generator": "p2data.synth",
            "created_with": f"p2data {p2data.__version__}",
            "config": record,
            "frames_per_sequence": cfg.frames,
            "image_size": {"width": manifest.width, "height": manifest.height},
            "calibration": cal.to_dict(),
            "depth_invalid": {"no_return": 0, "beyond_range": 65535},
            "room_size_m": scene.room_size_m.tolist(),
            "mesh": "mesh.ply",
            "sequences": sequences,
        }
        (tmp / SYNTH_INFO).write_text(json.dumps(info, indent=1))
        if final.exists():
            shutil.rmtree(final)
        tmp.rename(final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("wrote synthetic scene %s (%d sequences x %d frames)", final, cfg.sequences,
             cfg.frames)
    return sorted(p for p in final.rglob("*") if p.is_file())
