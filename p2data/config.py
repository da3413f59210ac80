"""One frozen config dataclass per command, with units in field names and named presets.

The CLI builds these from flags; library steps take them; outputs store ``to_dict()``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from p2data.catalog import EXPORTERS, READERS
from p2data.errors import InputError
from p2data.fields import content_field, names_with, record_field, run_field, stored_values
from p2data.names import relative_name_problem
from p2data.presets import BUILD_PAIRS_PRESETS, OVERLAPS

#: The sources ``--dataset`` names (p2data.catalog.READERS; 7scenes is the default).
DATASETS = tuple(READERS)


#: Layouts `p2data synth --layout` writes.
SYNTH_LAYOUTS = ("7scenes", "12scenes", "scannet", "scannet-sens", "rgbdscenes", "folder")

#: Layouts that hold a varied scene's own sensor (intrinsics and extrinsics per scene) or,
#: for 7scenes, the dataset's one calibration.
VARIETY_LAYOUTS = ("folder", "7scenes")

def _to_jsonable(d: dict) -> dict:
    return {k: str(v) if isinstance(v, Path) else list(v) if isinstance(v, tuple) else v
            for k, v in d.items()}


#: Depth noise models of `p2data synth` (p2data.synth.room.simulate_kinect_depth).
DEPTH_NOISE_MODELS = ("quadratic", "constant")


@dataclass(frozen=True)
class SynthConfig:
    """`p2data synth`: a synthetic scene in 7-Scenes layout.

    Attributes:
        out_dir: dataset root; the scene goes to ``out_dir/scene``.
        scene: scene name.
        num_sequences: number of sequences (the last ``num_test_sequences`` form the test
            split).
        frames_per_sequence: frames per sequence.
        seed: seeds everything.
        num_test_sequences: how many of the sequences go to TestSplit.txt (default: 1 if
            there are several, else 0).
        depth_noise_sigma_m: depth noise sigma; 0 = noiseless.
        depth_noise_model: ``quadratic`` (sigma at 1 m, growing with z^2 as a Kinect's) or
            ``constant`` (the same sigma at every depth).
        n_objects: central objects in the room.
        n_clutter: small objects on the floor and reliefs on the walls (local geometric
            detail for geometry-only point descriptors).
        step_m: camera travel per frame.
        layout: the source layout written: ``7scenes`` (default), ``12scenes`` (one room:
            info.txt, split.txt, data/; 1296x968 JPEG colour beside 640x480 depth),
            ``scannet`` (exported scans ``<scene>_NN/``: color/, depth/, pose/, intrinsic/)
            or ``scannet-sens`` (scans ``<scene>_NN/<scene>_NN.sens``), one scan per
            sequence, or ``rgbdscenes`` (``imgs/scene_NN/``, ``pc/NN.pose``; train videos
            from scene_01, test videos from scene_11), or ``folder`` (a capture described
            by ``scene.toml``, which holds the scene's own cameras).
        overwrite: replace an existing scene.
        num_scenes: how many scenes: 1 writes ``scene``; N > 1 writes ``scene-SEED`` for the
            N seeds ``seed``, ``seed + 1``, ... (each scene its own seed).
        variety: draw every choice of each scene from its seed (p2data.synth.variety: room
            shape and size, furniture, clutter, textures, lights, exposure, a Kinect-v1-like
            sensor with its own cameras in the folder layout), recorded in synth.json;
            ``n_objects`` / ``n_clutter`` / ``depth_noise_*`` / ``step_m`` are then drawn.
        workers: processes writing scenes at once (num_scenes > 1); does not change the
            output.
        exact_depth: with ``variety``, no depth noise and no disparity quantisation (the
            holes, cameras, lights, exposure and blur stay): depth as exact as the labels'
            checks against the true mesh need. Kinect-like noise puts back-projected
            fragment points about sigma(z) off the true surface (6 mm at 2 m).
        photo_textures: with ``variety``, half of the materials are photographs that
            scikit-image ships (p2data.synth.photos; CC0 or public domain, each licence
            recorded in synth.json; ``pip install 'p2data[photos]'``) instead of procedural
            textures.
    """

    out_dir: Path = run_field()
    scene: str = content_field("synth")
    num_sequences: int = content_field(2)
    frames_per_sequence: int = content_field(60)
    seed: int = content_field(0)
    num_test_sequences: int | None = content_field(None)
    depth_noise_sigma_m: float = content_field(0.0)
    depth_noise_model: str = content_field("quadratic")
    n_objects: int = content_field(10)
    n_clutter: int = content_field(0)
    step_m: float = content_field(0.015)
    layout: str = content_field("7scenes")
    overwrite: bool = run_field(False)
    num_scenes: int = run_field(1)
    variety: bool = content_field(False)
    workers: int = run_field(1)
    exact_depth: bool = content_field(False)
    photo_textures: bool = content_field(False)

    def __post_init__(self) -> None:
        for name in ("exact_depth", "photo_textures"):
            if getattr(self, name) and not self.variety:
                raise InputError(f"{name} applies to varied scenes only: add --variety (a "
                                 f"plain synthetic scene has exact depth and procedural "
                                 f"textures)")
        if self.num_scenes < 1 or self.workers < 1:
            raise InputError(f"num_scenes and workers must be >= 1, got {self.num_scenes}, "
                             f"{self.workers}")
        if self.variety and self.layout not in VARIETY_LAYOUTS:
            raise InputError(f"--variety writes the layouts {', '.join(VARIETY_LAYOUTS)} "
                             f"(folder: each scene with its own cameras), not {self.layout}")
        if self.num_sequences < 1:
            raise InputError(f"num_sequences must be >= 1, got {self.num_sequences}")
        if self.frames_per_sequence < 1:
            raise InputError(f"frames_per_sequence must be >= 1, got "
                             f"{self.frames_per_sequence}")
        if self.num_test_sequences is None:
            # One held-out sequence when there are several, as every 7-Scenes scene has.
            object.__setattr__(self, "num_test_sequences", min(1, self.num_sequences - 1))
        if not 0 <= self.num_test_sequences < self.num_sequences:
            raise InputError(f"num_test_sequences must be in [0, {self.num_sequences - 1}], "
                             f"got {self.num_test_sequences}")
        if self.depth_noise_sigma_m < 0:
            raise InputError(f"depth_noise_sigma_m must be >= 0, got {self.depth_noise_sigma_m}")
        if self.depth_noise_model not in DEPTH_NOISE_MODELS:
            raise InputError(f"depth_noise_model must be one of {', '.join(DEPTH_NOISE_MODELS)}, "
                             f"got {self.depth_noise_model!r}")
        if not self.scene or "/" in self.scene or self.scene.startswith("."):
            raise InputError(f"scene must be a plain folder name, got {self.scene!r}")
        if self.layout not in SYNTH_LAYOUTS:
            raise InputError(f"layout must be one of {', '.join(SYNTH_LAYOUTS)}, got "
                             f"{self.layout!r}")
        if self.layout == "rgbdscenes" and (self.num_sequences - self.num_test_sequences > 10
                                            or self.num_test_sequences > 4):
            raise InputError("the RGB-D Scenes v2 layout numbers train and val videos 1-10 "
                             "and test videos 11-14: at most 10 train and 4 test sequences")
        if self.layout == "12scenes" and self.num_sequences > 1 and self.num_test_sequences != 1:
            raise InputError("the 12-Scenes layout holds exactly one test sequence (the first "
                             "of split.txt): use test_sequences=1")

    def to_dict(self) -> dict:
        return _to_jsonable(asdict(self))


@dataclass(frozen=True)
class CheckDatasetConfig:
    """`p2data check-dataset`.

    Attributes:
        root: dataset root holding ``<scene>/`` folders or ``<scene>.zip`` files.
        scenes: scenes to check; empty = every scene found under root.
        dataset: the source (see :data:`DATASETS`).
    """

    root: Path = content_field()
    scenes: tuple[str, ...] = content_field(())
    dataset: str = content_field("7scenes")

    def __post_init__(self) -> None:
        if self.dataset not in DATASETS:
            raise InputError(f"dataset must be one of {', '.join(DATASETS)}, got "
                             f"{self.dataset!r}")

    def to_dict(self) -> dict:
        return _to_jsonable(asdict(self))


#: Largest depth_tolerance_m: a shard's residual steps (p2data.schema's
#: MAX_DEPTH_RESIDUAL_M, 3.2767 m) hold every residual of a visible point.
MAX_DEPTH_TOLERANCE_M = 3.0


#: Frames per shard when frames_per_shard is not set (rounded down to whole fragments).
SHARD_FRAMES = 100


@dataclass(frozen=True)
class BuildPairsConfig:
    """`p2data build-pairs`: fragments, pairs and labelled correspondences (each field's help
    says what it is: ``p2data build-pairs --help`` prints them with every preset's value).

    ``root``, ``scene`` and ``dataset`` are the options every command shares (``--scene``
    takes several scenes, built one after the other); ``sequences`` is a selection, so it is
    not stored in the shards (a shard does not depend on it); ``split`` None is resolved
    when the build opens the scene (:func:`p2data.stages.pairs.build_pairs`).
    """

    root: Path = run_field(help="dataset root (<root>/<scene>/ or <root>/<scene>.zip)")
    scene: str = content_field(help="scene name")
    out_dir: Path = run_field(
        flag="--out", help="Output root (a folder): OUT/SCENE/*.h5 and OUT/manifest.json "
                           "[default: out/pairs for the p2net preset, out/pairs-PRESET for "
                           "the others].")
    dataset: str = content_field("7scenes", choices=DATASETS,
                                 help="The source's layout (docs/sources.md).")
    sequences: tuple[str, ...] = run_field(
        (), cli="list", help="Only these sequences of the split [default: all of them].")
    split: str | None = content_field(
        None, choices=("train", "val", "test", "all"),
        help="Which sequences: train, val (rgbdscenes scenes 9-10, ScanNet), test or all "
             "[default: train where the source has a split, else all].")
    preset: str = record_field(
        "p2net", choices=tuple(BUILD_PAIRS_PRESETS),
        help="Named defaults; the flags below override them (cpu: the p2net preset at 2.5 cm "
             "voxels, what p2net-train --preset cpu trains on).")
    workers: int = run_field(
        1, help="Processes (local), or CPUs of a local Ray instance (the output is the same "
                "for any count).")
    executor: str = run_field("local", choices=("local", "ray"),
                              help="ray: every shard a Ray task (pip install p2data[ray]).")
    ray_address: str | None = run_field(
        None, help="Ray cluster to join (auto, ray://HOST:10001) [default: a local Ray].")
    overwrite: bool = run_field(False, cli="flag",
                                help="Rebuild shards that already exist.")
    on_error: str = content_field("fail", choices=("fail", "skip"),
                                  help="skip: leave bad frames out and record why.")
    fragments: str = content_field(
        "backproject", choices=("backproject", "tsdf"),
        help="backproject: voxel centroids of the fused depth; tsdf: the surface of a TSDF "
             "(an open3d VoxelBlockGrid).")
    frames_per_fragment: int = content_field(
        5, help="Consecutive frames fused into one fragment.")
    voxel_size_m: float = content_field(
        0.015, flag="--voxel-size", help="Fragment voxel size (the points' centroids), metres.")
    tsdf_voxel_size_m: float = content_field(
        0.01, flag="--tsdf-voxel-size", help="TSDF voxel size (tsdf), metres.")
    tsdf_trunc_voxels: float = content_field(
        4.0, flag="--tsdf-trunc", help="TSDF truncation (tsdf), in voxels.")
    depth_max_m: float = content_field(
        4.0, flag="--depth-max", help="Depth beyond this is not fused, metres.")
    pairs: str = content_field(
        "own", choices=("own", "cross"),
        help="own: each image with its own chunk's fragment; cross: with fragments that do "
             "not hold it.")
    across_sequences: bool = content_field(
        False, cli="switch", flag="--across-sequences/--within-sequence",
        help="cross: also pair with fragments of the split's other sequences (never across "
             "train/test).")
    min_overlap: float = content_field(
        0.3, help="cross: least overlap of a pair (--overlap says what it counts).")
    max_pairs_per_frame: int = content_field(
        3, help="cross: fragments kept per image, highest overlap first.")
    overlap: str = content_field(
        "labels", choices=OVERLAPS, stored_if_set=True,
        help="cross: a pair's overlap (docs/benchmark.md, \"The overlap\"): labels (labelled "
             "points / fragment points); image (the share of the image's depth points, "
             "back-projected and voxelised at --overlap-voxel, with a fragment point within "
             "--overlap-radius); fragment (the share of the fragment's points with an image "
             "depth point within --overlap-radius: how much of the fragment the image sees); "
             "min (the smaller of image and fragment).")
    overlap_radius_m: float = content_field(
        0.0375, flag="--overlap-radius", stored_if_set=True,
        help="--overlap image|fragment|min: the distance that counts as covered (vision3d's "
             "matching radius), metres.")
    overlap_voxel_m: float | None = content_field(
        None, flag="--overlap-voxel", stored_if_set=True, metavar="M",
        help="--overlap image|fragment|min: the voxel both sides are counted at, metres "
             "(default: --voxel-size; coarser re-voxelises the fragment's points too).")
    max_frame_gap: int = content_field(
        0, stored_if_set=True, metavar="N",
        help="cross: pair an image only with fragments that fused a frame within N frames "
             "of it (0: any fragment of the candidates).")
    pair_own_fragment: bool = content_field(
        False, cli="switch", flag="--pair-own-fragment/--no-own-fragment", stored_if_set=True,
        help="cross: also pair an image with the fragment fused from its own chunk.")
    image_stride: int = content_field(
        1, stored_if_set=True,
        help="Pair only the images of frames whose index is a multiple of this (1: every "
             "frame); fragments still fuse every frame.")
    calibration: str = content_field(
        "registered", choices=("registered", "raw"),
        help="registered: colour camera by the published extrinsics, depth registered into "
             "it; raw: as P2-Net did (docs/conventions.md).")
    min_correspondences: int = content_field(
        128, help="Pairs with fewer labelled points are dropped (counted).")
    min_fragment_points: int = content_field(
        128, help="Fragments with fewer points are dropped (counted).")
    border_px: float = content_field(
        5.0, flag="--border",
        help="Projections closer to the image edge are not labelled, pixels.")
    depth_tolerance_m: float = content_field(
        0.03, flag="--depth-tolerance",
        help="Visibility: largest |z - registered depth|, metres.")
    min_view_cos: float = content_field(
        0.3, help="tsdf: a point is labelled when its normal faces the camera by at least "
                  "this cosine (0.3: within 72.5 degrees of head-on).")
    plane_normal_radius_m: float = content_field(
        0.03, flag="--plane-normal-radius",
        help="tsdf: radius of the local plane whose normal must face the camera too (0: off, "
             "the TSDF gradient alone, as shards made before this field; "
             "docs/benchmarks-history.md, 'TSDF labels'), metres.")
    free_space_near_m: float = content_field(
        0.8, flag="--free-space-near",
        help="Labels need the depth camera to have seen the colour camera's line of sight "
             "free from this distance on (the sensor's minimum range: 0.8 m for the Kinect v1, "
             "whose 7-Scenes depth has no value below 801 mm; 0: no such test), metres.")
    safe_radius_px: float = content_field(
        12.0, help="R_I of the P2-Net loss, stored in the shards, pixels.")
    safe_radius_m: float = content_field(
        0.015, help="R_P of the P2-Net loss, stored in the shards, metres.")
    frames_per_shard: int | None = content_field(
        None, help="Frames per shard, a multiple of --frames-per-fragment (None: the largest "
                   "multiple up to 100); longer sequences are split into parts, the units of "
                   "parallel work.")

    def __post_init__(self) -> None:
        choices = {"split": (None, "train", "val", "test", "all"),
                   "on_error": ("fail", "skip"),
                   "fragments": ("backproject", "tsdf"), "pairs": ("own", "cross"),
                   "calibration": ("registered", "raw"), "preset": tuple(BUILD_PAIRS_PRESETS),
                   "overlap": OVERLAPS,
                   "dataset": DATASETS, "executor": ("local", "ray")}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise InputError(f"{name} must be one of "
                                 f"{', '.join(a for a in allowed if a is not None)}, "
                                 f"got {getattr(self, name)!r}")
        positive = ("workers", "frames_per_fragment", "voxel_size_m", "tsdf_voxel_size_m",
                    "tsdf_trunc_voxels", "depth_max_m", "max_pairs_per_frame",
                    "depth_tolerance_m", "safe_radius_px", "safe_radius_m", "frames_per_shard",
                    "image_stride", "overlap_radius_m")
        fpf = self.frames_per_fragment
        if self.frames_per_shard is None and isinstance(fpf, int) and fpf > 0:
            object.__setattr__(self, "frames_per_shard", max(fpf, SHARD_FRAMES // fpf * fpf))
        for name in positive:
            if not getattr(self, name) > 0:
                raise InputError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.frames_per_shard % fpf:
            fit = max(fpf, self.frames_per_shard // fpf * fpf)
            raise InputError(
                f"--frames-per-shard {self.frames_per_shard} must be a multiple of "
                f"--frames-per-fragment {fpf} (config fields frames_per_shard, "
                f"frames_per_fragment): a shard holds whole fragments. Pass "
                f"--frames-per-shard {fit}, or leave it unset to get the largest multiple of "
                f"{fpf} up to {SHARD_FRAMES}")
        if not 0 <= self.min_overlap <= 1:
            raise InputError(f"min_overlap must be in [0, 1], got {self.min_overlap}")
        if self.min_correspondences < 1 or self.min_fragment_points < 1:
            raise InputError("min_correspondences and min_fragment_points must be >= 1")
        if self.border_px < 0:
            raise InputError(f"border_px must be >= 0, got {self.border_px}")
        if self.depth_tolerance_m > MAX_DEPTH_TOLERANCE_M:
            raise InputError(
                f"depth_tolerance_m must be at most {MAX_DEPTH_TOLERANCE_M} m, got "
                f"{self.depth_tolerance_m}: shards store depth residuals in 0.1 mm "
                "steps as int16 (docs/format.md)")
        for name in ("plane_normal_radius_m", "free_space_near_m"):
            if getattr(self, name) < 0:
                raise InputError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.across_sequences and self.pairs != "cross":
            raise InputError("across_sequences needs pairs='cross'")
        if self.pairs != "cross" and (self.overlap != "labels" or self.pair_own_fragment
                                      or self.max_frame_gap):
            raise InputError("--overlap, --pair-own-fragment and --max-frame-gap are cross "
                             "pairs' options: pass --pairs cross (or --preset matr)")
        if self.overlap_voxel_m is not None and not self.overlap_voxel_m > 0:
            raise InputError(f"overlap_voxel_m must be > 0, got {self.overlap_voxel_m}")
        if self.max_frame_gap < 0:
            raise InputError(f"max_frame_gap must be >= 0, got {self.max_frame_gap}")
        problem = relative_name_problem(self.scene, nested=True)
        if problem:
            raise InputError(f"--scene {self.scene!r}: {problem}; a scene is a folder (or "
                             "zip) under --root and names the output folder under --out")

    @classmethod
    def from_preset(cls, preset: str = "p2net", **overrides) -> BuildPairsConfig:
        """Preset values, then every override that is not None."""
        if preset not in BUILD_PAIRS_PRESETS:
            raise InputError(f"unknown preset {preset!r}; choose one of "
                             f"{', '.join(BUILD_PAIRS_PRESETS)}")
        values = {**BUILD_PAIRS_PRESETS[preset],
                  **{k: v for k, v in overrides.items() if v is not None}}
        return cls(preset=preset, **values)

    def to_dict(self) -> dict:
        return _to_jsonable(asdict(self))

    def data_dict(self) -> dict:
        """The ``content`` and ``record`` fields: the config every shard stores."""
        keep = stored_values(self, names_with(type(self), "content", "record"))
        return {k: v for k, v in self.to_dict().items() if k in keep}

    def content_dict(self) -> dict:
        """The ``content`` fields: what a re-run compares with a shard's stored config
        (``preset`` is only recorded: another preset name with the same values keeps the
        shards)."""
        keep = stored_values(self, names_with(type(self), "content"))
        return {k: v for k, v in self.to_dict().items() if k in keep}

    def run_dict(self) -> dict:
        """The ``run`` fields (the manifest's ``run``)."""
        keep = names_with(type(self), "run")
        return {k: v for k, v in self.to_dict().items() if k in keep}


#: Target layouts of `p2data export` (p2data.export.MODULES: one module each).
EXPORT_FORMATS = tuple(EXPORTERS)


@dataclass(frozen=True)
class ExportConfig:
    """`p2data export`: shards into the files another project's own loader reads.

    Attributes:
        to: the target layout (see :data:`EXPORT_FORMATS` and docs/export.md).
        shards: shard files, folders, globs or a build manifest.
        out_dir: the output folder (empty, new, or an earlier export of the same format).
        overwrite: replace an earlier export in ``out_dir``.
        val_sequences: ``2d3dmatr``: train sequences written as the ``val`` subset:
            ``last`` (the last train sequence of every scene with two or more), ``none``,
            or a comma list of ``seq`` / ``scene/seq`` names.
        intrinsics_mismatch: formats with one camera per scene (``2d3dmatr``, ``p2net``):
            ``error`` refuses a scene whose pairs differ in K or image size, naming two of
            them; ``skip`` leaves out the pairs whose camera differs from the scene's first
            (counted in export.json).
        scenes: only the shards of these scenes (empty: every scene of the shards).
    """

    to: str = content_field()
    shards: tuple[str, ...] = content_field()
    out_dir: Path = run_field()
    scenes: tuple[str, ...] = content_field(())
    overwrite: bool = run_field(False)
    val_sequences: str = content_field("last")
    intrinsics_mismatch: str = content_field("error")

    def __post_init__(self) -> None:
        if self.to not in EXPORT_FORMATS:
            raise InputError(f"to must be one of {', '.join(EXPORT_FORMATS)}, got {self.to!r}")
        if self.intrinsics_mismatch not in ("error", "skip"):
            raise InputError("intrinsics_mismatch must be error or skip, got "
                             f"{self.intrinsics_mismatch!r}")
        if not self.shards:
            raise InputError("give the shards to export (--shards)")
        if not self.val_sequences.strip():
            raise InputError("val_sequences must be last, none or sequence names")

    def to_dict(self) -> dict:
        return _to_jsonable(asdict(self))

    def options(self) -> dict:
        """What the output depends on besides the shards (export.json's signature)."""
        opts = {"intrinsics_mismatch": self.intrinsics_mismatch}
        if self.to == "2d3dmatr":
            opts["val_sequences"] = self.val_sequences
        return opts


@dataclass(frozen=True)
class DownloadConfig:
    """`p2data download`.

    Attributes:
        source: a source of data_manifests/downloads.json.
        root: folder the source's own folder goes under (``root/7scenes/chess.zip``).
        scenes: archives to fetch (registry names, or a release's scene); empty = all.
        mirror: base URL holding each archive under its file name (None: the registry's).
        timeout_s: seconds without data before a try fails.
        retries: tries after the first; backoff_s: seconds before the first, doubled.
    """

    source: str = content_field()
    root: Path = run_field(Path("data"))
    scenes: tuple[str, ...] = content_field(())
    mirror: str | None = run_field(None)
    timeout_s: float = run_field(60.0)
    retries: int = run_field(5)
    backoff_s: float = run_field(1.0)

    def __post_init__(self) -> None:
        if not self.timeout_s > 0 or self.retries < 0 or self.backoff_s < 0:
            raise InputError(f"download needs --timeout > 0, --retries >= 0, --backoff >= 0; "
                             f"got {self.timeout_s}, {self.retries}, {self.backoff_s}")

    def to_dict(self) -> dict:
        return _to_jsonable(asdict(self))
