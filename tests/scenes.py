"""Scenes the tests build from the session's synthetic scene, shared by several test
modules (a test module never imports another), and made_once: read-only data made once per
test run for every test process."""

from __future__ import annotations

import fcntl
import json
import os
import shutil
from pathlib import Path

from p2data.datasets.facts import load_manifest

SCENE_TOML = """
sequences = ["seq-01", "seq-02"]

[splits]
train = ["seq-01"]
test = ["seq-02"]

[files]
color = "frame-{{index:06d}}.color.png"
depth = "frame-{{index:06d}}.depth.png"
pose = "frame-{{index:06d}}.pose.txt"

[depth]
scale = {scale}
invalid = [0, 65535]

[color_camera]
width = 640
height = 480
fx = 525.0
fy = 525.0
cx = 320.0
cy = 240.0

[depth_camera]
width = 640
height = 480
fx = 585.0
fy = 585.0
cx = 320.0
cy = 240.0

[pose]
convention = "camera_to_world"
camera = "depth"
"""



def folder_scene(synth_root: Path, dst: Path, scale: float = 1000.0) -> Path:
    """The synthetic 7-Scenes-layout scene described by a scene.toml instead."""
    shutil.copytree(synth_root / "synth", dst / "capture")
    T = load_manifest().calibration("registered").T_color_depth
    # Top-level keys come before the first table.
    (dst / "capture" / "scene.toml").write_text(
        f"T_color_depth = {json.dumps(T.tolist())}\n" + SCENE_TOML.format(scale=scale))
    for f in ("TrainSplit.txt", "TestSplit.txt"):
        (dst / "capture" / f).unlink()
    return dst


def made_once(tmp_path_factory, name: str, make) -> Path:
    """``make(folder)`` once per test run, for every test process: with pytest-xdist the
    first process to ask makes it in the run's shared temporary folder (under a lock) and
    the others wait and read it. For read-only data only."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # the folder every worker's own one lies in
    folder, made = base / f"shared-{name}", base / f"shared-{name}.made"
    with open(base / f"shared-{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not made.exists():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            make(folder)
            made.write_text("")
    return folder
