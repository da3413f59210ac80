"""`p2data synth`: write a synthetic scene in the exact layout of a source (the layouts:
:mod:`p2data.synth.layouts`).

Every layout adds ``mesh.ply`` (ground-truth mesh, world frame) and ``synth.json`` (config,
calibration, the true poses of both cameras and the frame numbers) beside the data.

A scene is first written to a temporary sibling folder and renamed when complete, so an
interrupted run never leaves a half scene under the final name.
"""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import open3d as o3d

import p2data
from p2data.config import SynthConfig
from p2data.datasets.base import SYNTH_INFO
from p2data.datasets.facts import sequence_name
from p2data.datasets.rgbdscenes import load_rgbdscenes_manifest
from p2data.errors import OutputExists, WriteError
from p2data.progress import progress
from p2data.stages.workers import pin_threads
from p2data.synth.layouts import CameraPair, camera_pair, writer
from p2data.synth.room import build_scene, render_frame, trajectory
from p2data.synth.variety import build_room, draw_params
from p2data.synth.variety_render import exposure_walk, render_varied_frame, varied_trajectory

log = logging.getLogger(__name__)


#: synth.json's config keys before SynthConfig named its counts num_* (read as the new ones).
_OLD_NAMES = {"sequences": "num_sequences", "frames": "frames_per_sequence",
              "test_sequences": "num_test_sequences"}


def _renamed(record: dict) -> dict:
    return {_OLD_NAMES.get(k, k): v for k, v in record.items()}


def _existing(final: Path, record: dict, cfg: SynthConfig) -> bool:
    """Whether ``final`` already holds this scene (OutputExists when another one)."""
    if not final.exists():
        return False
    try:
        old = _renamed(json.loads((final / SYNTH_INFO).read_text())["config"])
    except (OSError, ValueError, KeyError):
        old = None
    if old == record and not cfg.overwrite:
        log.info("%s already holds this synthetic scene; nothing to do", final)
        return True
    if not cfg.overwrite:
        raise OutputExists(
            f"{final}: exists and was not made with this config; pass --overwrite to "
            "replace it or choose another --out/--scene"
        )
    return False


def synth_scene(cfg: SynthConfig) -> list[Path]:
    """Generate the scene described by ``cfg``.

    Re-running with the same config returns the existing files untouched; a different
    config needs ``overwrite=True``.

    Returns:
        Every file written (of every scene folder of the layout), sorted.

    Raises:
        FileExistsError: the scene exists with another config and ``overwrite`` is False.
    """
    if cfg.num_scenes > 1:
        return synth_scenes(cfg)
    out = Path(cfg.out_dir)
    record = _record(cfg)
    names = _folder_names(cfg)
    if all(_existing(out / n, record, cfg) for n in names):
        return sorted(p for n in names for p in (out / n).rglob("*") if p.is_file())
    units = float(load_rgbdscenes_manifest()["depth"]["scale"]) \
        if cfg.layout == "rgbdscenes" else 1000.0
    rng = np.random.default_rng(cfg.seed)
    if cfg.variety:
        scene, cams, frames_of = _varied(cfg, units)
    else:
        cams = camera_pair(cfg.layout)
        scene = build_scene(rng, n_objects=cfg.n_objects, n_clutter=cfg.n_clutter)
        frames_of = None
    rc = scene.raycasting_scene()
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{cfg.scene}.tmp-", dir=out))
    try:
        n_train = cfg.num_sequences - cfg.num_test_sequences
        seq_names = [sequence_name(i + 1) for i in range(cfg.num_sequences)]
        # 12-Scenes lists its test sequence first; frame numbers run across sequences.
        order = seq_names[n_train:] + seq_names[:n_train] if cfg.layout == "12scenes" \
            else seq_names
        out_writer = writer(tmp, cfg, cams)
        start = rng.uniform(0, 2 * np.pi)
        sequences = {}
        for s, seq in enumerate(seq_names):
            # Neighbouring start angles so sequences see overlapping parts of the room.
            if frames_of is None:
                poses = trajectory(scene, np.random.default_rng([cfg.seed, s]),
                                   cfg.frames_per_sequence,
                                   start + 0.5 * s, step_m=cfg.step_m)
                frames = (render_frame(scene, rc, poses[i], cams.K_depth, cams.K_color,
                                       cams.T_color_depth,
                                       np.random.default_rng([cfg.seed, s, i]),
                                       *cams.depth_hw, cfg.depth_noise_sigma_m, cams.color_hw,
                                       cfg.depth_noise_model, units)
                          for i in range(cfg.frames_per_sequence))
            else:
                poses, frames = frames_of(rc, s, start + 0.5 * s)
            base = order.index(seq) * cfg.frames_per_sequence if cfg.layout == "12scenes" else 0
            T_world_color = []
            for i, f in enumerate(progress(frames, cfg.frames_per_sequence,
                                           f"synth {cfg.scene}/{seq}",
                                           every=max(1,
                                                     cfg.frames_per_sequence // 4), unit="frame")):
                out_writer.frame(seq, i, f, base + i)
                T_world_color.append(f.T_world_color.tolist())
            out_writer.end_sequence(seq)
            name, extra = out_writer.truth(seq)
            sequences[name] = {
                "split": "train" if s < n_train else "test",
                "frame_numbers": list(range(base, base + cfg.frames_per_sequence)),
                "T_world_depth": poses.tolist(),
                "T_world_color": T_world_color,
                **extra,
            }
        folders = out_writer.finish(order, n_train)
        if cfg.layout == "12scenes":
            # split.txt's sequenceK is what the reader calls seq-0K.
            sequences = {sequence_name(k): sequences[name] for k, name in enumerate(order)}
        _write_truth(tmp, folders, cfg, record, cams, scene, sequences)
        for n in folders:
            if (out / n).exists():
                shutil.rmtree(out / n)
            (tmp / n).rename(out / n)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    log.info("wrote synthetic scene %s in the %s layout (%d sequences x %d frames)",
             ", ".join(folders), cfg.layout, cfg.num_sequences, cfg.frames_per_sequence)
    return sorted(p for n in folders for p in (out / n).rglob("*") if p.is_file())


def _record(cfg: SynthConfig) -> dict:
    """What a scene's synth.json records of its config (what its files depend on)."""
    record = {k: v for k, v in cfg.to_dict().items()
              if k not in ("out_dir", "overwrite", "workers")}
    if not cfg.variety:  # scenes written before variety existed keep their record
        del record["variety"], record["exact_depth"]
    if not cfg.photo_textures:  # ... and those before photo textures
        del record["photo_textures"]
    return record


def _varied(cfg: SynthConfig, units: float):
    """A varied scene (p2data.synth.variety) of ``cfg.seed``: the room, its cameras, and a
    function giving a sequence's poses and frames."""
    params = draw_params(cfg.seed)
    if cfg.exact_depth:
        params = replace(params, sensor=replace(params.sensor, noise_sigma_at_1m_m=0.0,
                                                disparity_k=0.0))
    if cfg.layout != "folder":  # the layout's one calibration is the sensor's
        cams = camera_pair(cfg.layout)
        params = replace(params, sensor=replace(
            params.sensor, K_depth=cams.K_depth.tolist(), K_color=cams.K_color.tolist(),
            T_color_depth=cams.T_color_depth.tolist(), depth_hw=cams.depth_hw,
            color_hw=cams.color_hw))
    room = build_room(params, cfg.photo_textures)
    sn = room.params.sensor
    cams = CameraPair(np.asarray(sn.K_depth), tuple(sn.depth_hw), np.asarray(sn.K_color),
                      tuple(sn.color_hw), np.asarray(sn.T_color_depth))

    def frames_of(rc, s: int, start: float):
        poses = varied_trajectory(room, np.random.default_rng([cfg.seed, s]),
                                  cfg.frames_per_sequence,
                                  start)
        gains = exposure_walk(room.params, np.random.default_rng([cfg.seed, s, 99]),
                              cfg.frames_per_sequence)
        n = len(poses)
        return poses, (render_varied_frame(room, rc, poses[i], poses[min(i + 1, n - 1)],
                                           gains[i], np.random.default_rng([cfg.seed, s, i]),
                                           units) for i in range(n))

    return room, cams, frames_of


def scene_names(cfg: SynthConfig) -> list[tuple[str, int]]:
    """(scene name, seed) of every scene of ``cfg`` (``scene-SEED`` when several)."""
    if cfg.num_scenes == 1:
        return [(cfg.scene, cfg.seed)]
    return [(f"{cfg.scene}-{cfg.seed + k:04d}", cfg.seed + k) for k in range(cfg.num_scenes)]


def _one(cfg: SynthConfig) -> list[Path]:
    pin_threads()
    return synth_scene(cfg)


def synth_scenes(cfg: SynthConfig) -> list[Path]:
    """Write the ``cfg.num_scenes`` scenes of ``cfg`` (one seed each), ``cfg.workers`` at a
    time; returns every file written, sorted. The same as writing each alone."""
    cfgs = [replace(cfg, scene=name, seed=seed, num_scenes=1, workers=1)
            for name, seed in scene_names(cfg)]
    if cfg.workers == 1:
        files = [f for c in progress(cfgs, len(cfgs), "synth", every=1, unit="scene")
                 for f in synth_scene(c)]
    else:
        with ProcessPoolExecutor(max_workers=min(cfg.workers, len(cfgs)),
                                 mp_context=get_context("spawn")) as pool:
            files = [f for fs in progress(pool.map(_one, cfgs), len(cfgs), "synth", every=1,
                                          unit="scene") for f in fs]
    return sorted(files)


def _folder_names(cfg: SynthConfig) -> list[str]:
    if cfg.layout in ("scannet", "scannet-sens"):
        return [f"{cfg.scene}_{k:02d}" for k in range(cfg.num_sequences)]
    return [cfg.scene]


def _write_truth(tmp: Path, folders: list[str], cfg: SynthConfig, record: dict,
                 cams: CameraPair, scene, sequences: dict) -> None:
    """mesh.ply and synth.json in every scene folder (a scan holds its own sequence)."""
    for n in folders:
        d = tmp / n
        mesh_ok = o3d.io.write_triangle_mesh(str(d / "mesh.ply"), scene.to_legacy_mesh(),
                                             write_ascii=False)
        if not mesh_ok:
            raise WriteError(f"{d / 'mesh.ply'}: open3d could not write the mesh")
        if cfg.layout in ("scannet", "scannet-sens"):
            seq = sequence_name(int(n.rsplit("_", 1)[1]) + 1)
            seqs = {n: sequences[seq]}  # the reader names a scan's sequence after the scan
        else:
            seqs = sequences
        info = {
            "generator": "p2data.synth",
            "created_with": f"p2data {p2data.__version__}",
            "config": record,
            "layout": cfg.layout,
            "frames_per_sequence": cfg.frames_per_sequence,
            "image_size": {"width": cams.color_hw[1], "height": cams.color_hw[0]},
            "calibration": cams.to_dict(),
            "depth_invalid": {"no_return": 0, "beyond_range": 65535},
            "room_size_m": scene.room_size_m.tolist(),
            "mesh": "mesh.ply",
            "sequences": seqs,
        }
        if cfg.variety:
            info["params"] = scene.params.to_dict()
        (d / SYNTH_INFO).write_text(json.dumps(info, indent=1))
