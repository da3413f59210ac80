"""The network's configuration and the names of its choices, without torch: ModelConfig is
the one source of truth for the network's sizes and geometry and for the KPConv input
pyramid the data workers build (:meth:`ModelConfig.pyramid`); hard detection's official
values and K as a share of the image's pixels live here too (p2net-eval's defaults)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from p2data.errors import InputError
from p2data.fields import content_field
from p2net.model.pyramid import OFFICIAL_NEIGHBOR_LIMITS, PyramidConfig

#: The paper's pixel branch: channels and dilations per layer.
CHANNELS = (32, 32, 64, 64, 128, 128, 128, 128, 128)
DILATIONS = (1, 1, 1, 2, 2, 4, 4, 8, 16)
#: Which pixel convolutions have a learned bias (``pixel_bias``).
BIASES = ("official", "all")
#: Normalisations of the point branch (``norm``; p2net.model.kpconv.PointNorm).
NORMS = ("batch", "instance", "group", "none")
#: Decoder layouts of the point branch (``decoder``).
DECODERS = ("kpfcnn", "halving")
#: Block layouts of the point branch (``point_layout``; p2net.model.kpconv.PointBranch).
LAYOUTS = ("official", "slim")

#: The 3D hard-detection rules (p2net.model.keypoints.detect_3d).
RULES_3D = ("argmax", "any-channel")
#: Border (px of the network input) where no image keypoint is detected: the official
#: evaluation's ``--eof_mask 5`` (d2_lib.py ``pixel_hard_selection``).
BORDER_PX = 5
#: What a 3D neighbour list's padding (the shadow index) holds in the local-maximum test
#: (p2net.model.keypoints.candidates_3d): ``zero`` (the official d3f.py's shadow point of
#: zero features: a point whose list is padded and whose channel maximum is below 0 is no
#: maximum) or ``ignore`` (the padding never counts).
SHADOWS_3D = ("zero", "ignore")
#: K as a share of the input image's pixels, the default of p2net-eval and --localize.
DEFAULT_KEYPOINT_SHARE = 0.03


def keypoint_budget(keypoints: int | None, share: float, h: int, w: int) -> int:
    """K per side of a pair: ``keypoints`` when given, else ``share`` of the h x w pixels of
    the image the keypoints are found in (the network's input for our model; the official
    evaluation keeps 10000 of 640 x 480 pixels, 3.3 %), at least 1."""
    if keypoints is not None:
        return int(keypoints)
    return max(1, round(share * h * w))


@dataclass(frozen=True)
class ModelConfig:
    """Network sizes and geometry: the one source of truth for both.

    Defaults are the paper's and the official code's; narrow ``point_width`` /
    ``pixel_channels`` for CPU runs. The Dataset checks every shard's voxel size against
    ``first_voxel_m``. Each field's help says what it is (``p2net-train --help``).
    """

    point_width: int = content_field(
        128, flag="--width",
        help="First feature width of the point branch (doubling per level).")
    pixel_channels: tuple[int, ...] = content_field(
        CHANNELS, cli="ints", metavar="C,C,...",
        help="Channels of the pixel branch's layers (the last: the descriptor size).")
    pixel_dilations: tuple[int, ...] = content_field(
        DILATIONS, cli="ints", metavar="D,D,...",
        help="Dilations of the pixel branch's layers (the paper's 1,1,1,2,2,4,4,8,16: a 79 px "
             "receptive field, 12 % of a 640 px wide image).")
    descriptor_dim: int | None = content_field(
        None, cli="derived", help="the last of --pixel-channels")
    num_levels: int = content_field(5, help="Levels of the point branch's pyramid.")
    first_voxel_m: float = content_field(
        0.015, flag="--first-voxel",
        help="First pyramid voxel in metres (must equal the shards' voxel size).")
    conv_radius_voxels: float = content_field(
        2.5, flag="--conv-radius", help="KPConv radius in first voxels.")
    kp_extent_voxels: float = content_field(
        2.0, flag="--kp-extent", help="KPConv kernel points' extent in first voxels.")
    neighbor_limits: tuple[int, ...] = content_field(
        OFFICIAL_NEIGHBOR_LIMITS, cli="ints", metavar="N,N,...",
        help="Radius neighbours kept per pyramid level (the official data/common.py's).")
    point_in_channels: int = content_field(1, cli="derived", help="--point-features")
    norm: str = content_field(
        "instance", choices=NORMS,
        help="Point-branch normalisation: instance (each channel over a cloud's points), "
             "batch (over the batch's, running statistics in evaluation), group, or none "
             "(a bias alone: the official network).")
    decoder: str = content_field(
        "kpfcnn", choices=DECODERS,
        help="Point-branch decoder (halving: the earlier layout, for ablations).")
    pixel_bias: str = content_field(
        "official", choices=BIASES,
        help="Pixel-branch biases: official (none on the six convolutions before an "
             "activation, as d2_lib.py) or all (every layer: checkpoints written before this "
             "field).")
    point_layout: str = content_field(
        "official", choices=LAYOUTS,
        help="Point-branch blocks: official (P2-Net's d3f.py: a half-width first block, two "
             "resnet blocks a level, KPConv sums, no head bias) or slim (one resnet block a "
             "level, KPConv divided by the neighbour count: checkpoints written before this "
             "field).")

    nms_2d_px: float = content_field(
        0.0, metavar="R",
        help="Hard detection in an image keeps no two keypoints within R px of the network "
             "input before the rest (greedy suppression by score; 0: the official ranking "
             "by score alone). p2net-eval's default for this checkpoint.")
    nms_3d_m: float = content_field(
        0.0, metavar="R",
        help="Hard detection in a fragment keeps no two keypoints within R m before the rest "
             "(greedy suppression by score; 0: the official ranking by score alone). "
             "p2net-eval's default for this checkpoint.")
    min_neighbor_fraction: float = content_field(
        0.0, metavar="F",
        help="Hard detection in a fragment leaves out points with fewer radius neighbours "
             "than F x the cloud's median count: the fragment's cut, where truncated "
             "neighbourhoods give extreme features no other view repeats (0: every point, "
             "the official code). p2net-eval's default for this checkpoint.")

    def __post_init__(self) -> None:
        if self.nms_2d_px < 0 or self.nms_3d_m < 0 or not 0 <= self.min_neighbor_fraction <= 1:
            raise InputError(f"nms_2d_px and nms_3d_m must be >= 0 (0: none) and "
                             f"min_neighbor_fraction in [0, 1], got {self.nms_2d_px}, "
                             f"{self.nms_3d_m}, {self.min_neighbor_fraction}")
        for name, allowed in (("point_layout", LAYOUTS), ("pixel_bias", BIASES),
                              ("norm", NORMS), ("decoder", DECODERS)):
            if getattr(self, name) not in allowed:
                raise InputError(f"{name} must be one of {', '.join(allowed)}, got "
                                 f"{getattr(self, name)!r}")
        if len(self.neighbor_limits) != self.num_levels:
            raise InputError(f"neighbor_limits needs {self.num_levels} entries (num_levels), "
                             f"got {len(self.neighbor_limits)}")
        if self.descriptor_dim is None:
            object.__setattr__(self, "descriptor_dim", self.pixel_channels[-1])
        if len(self.pixel_dilations) != len(self.pixel_channels) or \
                min(self.pixel_dilations) < 1:
            raise InputError(f"pixel_dilations needs {len(self.pixel_channels)} entries >= 1 "
                             f"(one per layer of pixel_channels), got "
                             f"{tuple(self.pixel_dilations)}")
        if self.pixel_channels[-1] != self.descriptor_dim:
            raise InputError(f"pixel branch ends with {self.pixel_channels[-1]} channels, "
                             f"descriptor_dim is {self.descriptor_dim}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["pixel_channels"] = list(self.pixel_channels)
        d["pixel_dilations"] = list(self.pixel_dilations)
        d["neighbor_limits"] = list(self.neighbor_limits)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        d = dict(d)
        d.setdefault("pixel_bias", "all")  # written before the field: every layer had one
        d.setdefault("point_layout", "slim")  # likewise: the one layout there was
        for k in ("pixel_channels", "pixel_dilations", "neighbor_limits"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)

    def pyramid(self) -> PyramidConfig:
        """The KPConv input geometry this network expects."""
        return PyramidConfig(num_levels=self.num_levels, first_voxel_m=self.first_voxel_m,
                             conv_radius_voxels=self.conv_radius_voxels,
                             neighbor_limits=tuple(self.neighbor_limits))
