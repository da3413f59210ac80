"""What each training item holds (DataConfig) and the names of its choices, without torch."""

from __future__ import annotations

from dataclasses import dataclass

from p2data.errors import InputError
from p2data.fields import content_field

#: How the network's input image is normalised (p2net.data.augment.normalise_image).
IMAGE_NORMS = ("imagenet", "per-image")
#: Point jitter distributions (``jitter_kind``).
JITTER_KINDS = ("gaussian", "uniform")
#: Input channels of the point branch per choice of point features.
POINT_FEATURES = {"ones": 1, "ones+rgb": 4}


@dataclass(frozen=True)
class DataConfig:
    """What each item holds (each field's help says what it is: ``p2net-train --help``)."""

    num_correspondences: int = content_field(
        128, flag="--correspondences", help="Correspondences C sampled per item.")
    spacing: float = content_field(
        1.0,
        help="Sampled correspondences at least this many safe radii apart, in the image (R_I) "
             "and in the fragment (R_P), as the paper samples over the whole image: every "
             "other sample is then a true negative (0: uniform, samples may crowd inside one "
             "another's safe radius).")
    crop_px: int | None = content_field(
        None, flag="--crop",
        help="Random square image crops of SIZE px, keeping the correspondences inside them "
             "(the fragment stays whole).")
    crop_points: bool = content_field(
        False, cli="switch", flag="--crop-points/--whole-fragment",
        help="With --crop, also cut the fragment to the crop's view frustum (cheaper, but "
             "KPConv then sees a cut fragment; evaluation never crops).")
    resize: float = content_field(
        1.0, help="Image scale before cropping (0.5 = half resolution; K, the labels and the "
                  "pixel safe radius scaled with it).")
    scale_jitter: float = content_field(
        0.0, metavar="S",
        help="Training images resized by a factor drawn log-uniformly from [1/(1+S), 1+S] "
             "(0: none): the same metric fragment seen at other image scales.")
    jitter_m: float = content_field(
        0.005, flag="--jitter",
        help="Point jitter per axis in metres: the sigma (gaussian) or the width a of U[0, a) "
             "(uniform: the official loader's rand() * aug_noise, mean a/2, std a/sqrt(12)).")
    jitter_kind: str = content_field(
        "gaussian", choices=JITTER_KINDS,
        help="Point jitter distribution (uniform: the official code's).")
    image_norm: str = content_field(
        "imagenet", choices=IMAGE_NORMS,
        help="Input image normalisation: fixed ImageNet statistics, or each image's own mean "
             "and std (the official code's).")
    point_features: str = content_field(
        "ones", choices=tuple(POINT_FEATURES),
        help="Point-branch input: the paper's constant, or with colour (a constant 1 and the "
             "point's colour in [0, 1]).")
    photometric: float = content_field(
        0.0,
        help="Training-image augmentation strength s in [0, 1): brightness, contrast, "
             "saturation x [1-s, 1+s], Gaussian blur sigma in [0, 2s] px (0: none); labels "
             "unchanged, validation items never get it.")
    seed: int = content_field(
        0, cli="derived", help="--seed: item randomness is seeded from (seed, epoch, index)")

    def __post_init__(self) -> None:
        if self.point_features not in POINT_FEATURES:
            raise InputError(f"point_features must be one of {', '.join(POINT_FEATURES)}, got "
                             f"{self.point_features!r}")
        if self.num_correspondences < 1:
            raise InputError(f"num_correspondences must be >= 1, got {self.num_correspondences}")
        if not 0 <= self.photometric < 1:
            raise InputError(f"photometric must be in [0, 1), got {self.photometric}")
        if self.spacing < 0 or self.jitter_m < 0 or not self.resize > 0 or \
                self.scale_jitter < 0:
            raise InputError(f"spacing, jitter_m and scale_jitter must be >= 0 and resize > 0, "
                             f"got {self.spacing}, {self.jitter_m}, {self.scale_jitter}, "
                             f"{self.resize}")
        if self.jitter_kind not in JITTER_KINDS:
            raise InputError(f"jitter_kind must be one of {', '.join(JITTER_KINDS)}, got "
                             f"{self.jitter_kind!r}")
        if self.image_norm not in IMAGE_NORMS:
            raise InputError(f"image_norm must be one of {', '.join(IMAGE_NORMS)}, got "
                             f"{self.image_norm!r}")
