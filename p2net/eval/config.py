"""p2net-eval's configurations, without torch: the thresholds of every metric (Thresholds),
the pair evaluation (EvalConfig) and localisation (LocalizeConfig); each field's help says
what it is (``p2net-eval --help``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from p2data.errors import InputError
from p2data.fields import content_field, run_field
from p2net.eval.retrieval import ORACLE
from p2net.model.config import BORDER_PX, DEFAULT_KEYPOINT_SHARE, RULES_3D, SHADOWS_3D

#: The score that ranks keypoints in evaluation (Thresholds.eval_score).
EVAL_SCORES = ("official", "scaled")
#: PnP minimal solvers of the registration (Thresholds.pnp_solver): OpenCV's flags.
PNP_SOLVERS = ("epnp", "p3p")
#: The points whose RMSE between the estimated and true poses decides a registration
#: (Thresholds.rmse_points): the pair's labelled points, or the whole fragment.
RMSE_POINTS = ("labelled", "fragment")
#: Named threshold sets of `p2net-eval --protocol` (overrides of Thresholds' defaults, which
#: are P2-Net's own, the "p2net" protocol). "matr": the protocol of 2D3D-MATR (Li et al.,
#: ICCV 2023) that later 2D-3D papers report on 7-Scenes and RGB-D Scenes v2, from
#: minhaolee/2D3DMATR's experiments/*/config.py (eval.acceptance_radius 0.05,
#: inlier_ratio_threshold 0.1, rmse_threshold 0.1; ransac.distance_tolerance 8.0,
#: num_iterations 50000) and its eval.py (FMR counts IR >= the threshold; registration by
#: vision3d's registration_with_pnp_ransac: OpenCV's P3P RANSAC at its default confidence,
#: no refinement, at least 4 matches; RMSE over the cloud's points; each metric averaged
#: per scene, then over scenes).
PROTOCOLS: dict[str, dict] = {
    "p2net": {},
    "matr": {"inlier_m": 0.05, "fmr_inlier_ratio": 0.1, "fmr_at_least": True,
             "registration_rmse_m": 0.1, "pnp_reprojection_px": 8.0,
             "pnp_iterations": 50000, "pnp_solver": "p3p", "pnp_confidence": 0.99,
             "pnp_refine": False, "pnp_min_matches": 4, "rmse_points": "fragment"},
}
#: Precision of the network's inference.
PRECISIONS = ("fp32", "bf16")
#: Devices a command may run on.
DEVICES = ("auto", "cpu", "cuda")


@dataclass(frozen=True)
class Thresholds:
    """All thresholds of the evaluation (stored with every result)."""

    inlier_m: float = content_field(0.045, help="a match is correct within this (m)")
    fmr_inlier_ratio: float = content_field(0.5, help="FMR counts pairs above this IR")
    fmr_at_least: bool = content_field(
        False, help="FMR counts pairs whose IR is at least (not above) fmr_inlier_ratio")
    repeatability_m: float = content_field(0.02, help="keypoint repeatability distance (m)")
    registration_rmse_m: float = content_field(0.05, help="RR: pose RMSE below this (m)")
    localization_m: float = content_field(0.05, help="localisation: centre within (m)")
    localization_deg: float = content_field(5.0, help="localisation: rotation within (deg)")
    pnp_reprojection_px: float = content_field(8.0, help="PnP-RANSAC inlier distance (px)")
    pnp_iterations: int = content_field(2000, help="PnP-RANSAC iterations")
    pnp_solver: str = content_field(
        "epnp", choices=PNP_SOLVERS, help="PnP-RANSAC's minimal solver (OpenCV's flag)")
    pnp_confidence: float = content_field(0.999, help="PnP-RANSAC's confidence")
    pnp_refine: bool = content_field(
        True, help="refine the RANSAC pose by Levenberg-Marquardt on its inliers")
    pnp_min_matches: int = content_field(
        6, help="pairs with fewer matches are not registered (a failure)")
    rmse_points: str = content_field(
        "labelled", choices=RMSE_POINTS,
        help="the RMSE of RR over the pair's labelled points or the whole fragment")
    edge_ratio: float = content_field(10.0, help="r of the 2D edge test")
    min_neighbor_fraction: float = content_field(
        -1.0, help="3D candidates need >= this fraction of the cloud's median radius-neighbour "
                   "count (-1: the checkpoint's model.min_neighbor_fraction; 0: every point, "
                   "as the official code)")
    rule_3d: str = content_field(
        "any-channel", choices=RULES_3D,
        help="3D hard detection: any-channel (the official d3f.py) or argmax (the arg-max "
             "channel's local maximum, as in 2D)")
    border_px: int = content_field(
        BORDER_PX, help="image keypoints keep this far (px of the network input) from the "
                        "edge (the official --eof_mask 5; 0: every pixel)")
    shadow_3d: str = content_field(
        "zero", choices=SHADOWS_3D,
        help="3D padding in the local-maximum test: zero (the official shadow point) or "
             "ignore")
    fill_3d: bool = content_field(
        True, help="fill K point keypoints with points that are not detections when fewer "
                   "are detected (the official argsort does)")
    nms_2d_px: float = content_field(
        -1.0, help="image keypoints: no two within this radius (px of the network input) "
                   "before the rest (-1: the checkpoint's model.nms_2d_px; 0: none, the "
                   "official)")
    nms_3d_m: float = content_field(
        -1.0, help="fragment keypoints: no two within this radius (m) before the rest (-1: "
                   "the checkpoint's model.nms_3d_m; 0: none, the official)")
    eval_score: str = content_field(
        "official", choices=EVAL_SCORES,
        help="the score ranking keypoints: official (the test-time score of the unscaled "
             "maps) or scaled (the training score: each map divided by its maximum)")

    def __post_init__(self) -> None:
        for name in ("rule_3d", "shadow_3d", "eval_score", "pnp_solver", "rmse_points"):
            allowed = type(self).__dataclass_fields__[name].metadata["choices"]
            if getattr(self, name) not in allowed:
                raise InputError(f"{name} must be one of {', '.join(allowed)}, got "
                                 f"{getattr(self, name)!r}")
        if self.border_px < 0:
            raise InputError(f"border_px must be >= 0, got {self.border_px}")
        if self.pnp_min_matches < 4 or self.pnp_iterations < 1:
            raise InputError(f"pnp_min_matches must be >= 4 (a minimal PnP) and "
                             f"pnp_iterations >= 1, got {self.pnp_min_matches}, "
                             f"{self.pnp_iterations}")

    @classmethod
    def of(cls, protocol: str = "p2net", **overrides) -> Thresholds:
        """A protocol's thresholds (:data:`PROTOCOLS`), then ``overrides``."""
        if protocol not in PROTOCOLS:
            raise InputError(f"unknown protocol {protocol!r}; choose one of "
                             f"{', '.join(PROTOCOLS)}")
        return cls(**{**PROTOCOLS[protocol], **overrides})

    def departs_from(self, protocol: str) -> list[str]:
        """The fields whose values are not the protocol's."""
        want = Thresholds.of(protocol)
        return [f for f in type(self).__dataclass_fields__
                if getattr(self, f) != getattr(want, f)]


_THRESHOLDS_HELP = "Set a threshold of the metrics (repeatable)."


@dataclass(frozen=True)
class EvalConfig:
    """`p2net-eval`: the pair metrics of a checkpoint, a features file, or both."""

    shards: tuple[str, ...] = content_field(
        cli="list", help="Evaluation shards (files, folders, globs, a manifest); with "
                         "--localize: the query shards (test split).")
    checkpoint: Path | None = content_field(
        None, help="A *.pt written by p2net-train [default: none: score only --features].")
    features: Path | None = content_field(
        None, help="Score any method's keypoints and descriptors from this HDF5 file (layout: "
                   "docs/format.md, 'Features files') [default: none].")
    export_features: Path | None = run_field(
        None, help="Write the trained model's features to this file [default: none].")
    keypoints: int | None = content_field(
        None, help="K per image and fragment [default: none: --keypoint-share of the input "
                   "image's pixels].")
    keypoint_share: float = content_field(
        DEFAULT_KEYPOINT_SHARE, metavar="S",
        help="Without --keypoints: K = S x the pixels of the image the keypoints are found in "
             "(the network's input; a features file's: the shard's image), the same K for the "
             "fragment (the official 10000 of 640x480 is 3.3 %).")
    out: Path | None = run_field(
        None, flag="--results",
        help="Write every result to this JSON file [default: none: the table only].")
    device: str = run_field("auto", choices=DEVICES, help="auto: CUDA when there is one.")
    compare_untrained: bool = content_field(
        False, cli="flag",
        help="Also evaluate the same network with its initial weights (keeping at most as "
             "many keypoints per side as the trained one kept in that pair).")
    compare_random_scores: bool = content_field(
        False, cli="flag",
        help="Also score the trained network's detection rules (candidates, spread, cut, K) "
             "ranking by a random score instead of the learned one: what the score adds "
             "beyond the rules.")
    max_pairs: int | None = content_field(None, help="Evaluate at most N pairs [default: "
                                                     "all].")
    seed: int = content_field(0, help="Seed of the random-keypoint baseline.")
    resize: float | None = content_field(
        None, help="Image scale [default: the one the checkpoint was trained at].")
    workers: int = run_field(0, help="DataLoader processes reading pairs.")
    precision: str = content_field(
        "fp32", choices=PRECISIONS,
        help="Network inference precision (bf16: autocast, all but the last convolution).")
    protocol: str = content_field(
        "p2net", choices=tuple(PROTOCOLS),
        help="The metrics' threshold set: p2net (P2-Net's own: IR within 4.5 cm, FMR above "
             "0.5, RR below 5 cm) or matr (2D3D-MATR's, what 7-Scenes and RGB-D Scenes v2 "
             "papers report since 2023: IR within 5 cm, FMR at IR >= 0.1, RR below 10 cm "
             "after P3P-RANSAC of 50000 iterations at 8 px; docs/benchmark.md); --threshold "
             "overrides one value.")
    thresholds: Thresholds = content_field(
        default_factory=Thresholds, cli="assign", flag="--threshold", metavar="NAME=VALUE",
        help=_THRESHOLDS_HELP)
    export_matches: Path | None = run_field(
        None, help="Write each pair's matches and what scoring them needs (HDF5: "
                   "bench/peers/matr_protocol.py reads it) [default: none].")
    published: bool = run_field(
        False, cli="flag",
        help="With --protocol matr: print the published per-scene rows (2D3D-MATR and its "
             "re-run of P2-Net) beside ours, and store them in --results.")
    chart: Path | None = run_field(
        None, help="With --protocol matr: draw ours beside the published rows as a PNG bar "
                   "chart (needs matplotlib) [default: none].")

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOLS:
            raise InputError(f"protocol must be one of {', '.join(PROTOCOLS)}, got "
                             f"{self.protocol!r}")
        if self.protocol != "p2net" and self.thresholds == Thresholds():
            object.__setattr__(self, "thresholds", Thresholds.of(self.protocol))
        if (self.published or self.chart is not None) and self.protocol != "matr":
            raise InputError("--published and --chart compare with the published 7-Scenes "
                             "and RGB-D Scenes v2 tables, which use --protocol matr: pass it")
        if self.checkpoint is None and self.features is None:
            raise InputError("give a --checkpoint, a --features file, or both")
        if self.checkpoint is None and (self.export_features or self.compare_untrained):
            raise InputError("--export-features and --compare-untrained need a --checkpoint")
        if (self.keypoints is not None and self.keypoints < 1) or self.workers < 0:
            raise InputError(f"keypoints must be >= 1 and workers >= 0, got "
                             f"{self.keypoints} and {self.workers}")
        if not 0 < self.keypoint_share <= 1:
            raise InputError(f"keypoint_share must be in (0, 1], got {self.keypoint_share}")


@dataclass(frozen=True)
class LocalizeConfig:
    """`p2net-eval --localize` (its fields of the same name as EvalConfig's share their
    flags: --shards gives the queries)."""

    queries: tuple[str, ...] = content_field(
        cli="derived", help="--shards with --localize: the query shards (the test split)")
    map_shards: tuple[str, ...] = content_field(
        cli="list", help="With --localize: the map's shards (training split) [default: none; "
                         "required there].")
    checkpoint: Path | None = content_field(None, help="as p2net-eval's")
    features: Path | None = content_field(None, help="as p2net-eval's")
    map_fragments: int = content_field(
        3, help="With --localize and the oracle retrieval: candidate map fragments per query.")
    retrieval: str | None = content_field(
        None, metavar="PAIRS.txt|oracle",
        help="With --localize (required there): the map candidates of each query: the "
             "fragments holding its retrieved database images in an hloc pairs file (`query "
             "database` image names per line, relative to the scene), or `oracle`: those the "
             "ground-truth pose overlaps most (an upper bound of retrieval) [default: none: "
             "required].")
    retrieval_top_k: int = content_field(
        10, help="With --retrieval PAIRS.txt: retrieved database images used per query.")
    keypoints: int | None = content_field(None, help="as p2net-eval's")
    keypoint_share: float = content_field(DEFAULT_KEYPOINT_SHARE, help="as p2net-eval's")
    compare_untrained: bool = content_field(False, cli="flag", help="as p2net-eval's")
    device: str = run_field("auto", choices=DEVICES, help="as p2net-eval's")
    resize: float | None = content_field(None, help="as p2net-eval's")
    precision: str = content_field("fp32", choices=PRECISIONS, help="as p2net-eval's")
    out: Path | None = run_field(None, flag="--results", help="as p2net-eval's")
    max_queries: int | None = content_field(
        None, help="With --localize: localise at most N query images [default: all].")
    thresholds: Thresholds = content_field(
        default_factory=Thresholds, cli="assign", flag="--threshold", metavar="NAME=VALUE",
        help=_THRESHOLDS_HELP)

    def __post_init__(self) -> None:
        if self.max_queries is not None and self.max_queries < 1:
            raise InputError(f"max_queries must be >= 1, got {self.max_queries}")
        if not self.map_shards:
            raise InputError("localisation needs --map-shards (the training split's shards)")
        if self.checkpoint is None and self.features is None:
            raise InputError("give a --checkpoint, a --features file, or both")
        if not 0 < self.keypoint_share <= 1 or (self.keypoints is not None
                                                and self.keypoints < 1):
            raise InputError(f"keypoints must be >= 1 and keypoint_share in (0, 1], got "
                             f"{self.keypoints}, {self.keypoint_share}")
        if self.map_fragments < 1 or self.retrieval_top_k < 1:
            raise InputError(f"map_fragments and retrieval_top_k must be >= 1, got "
                             f"{self.map_fragments}, {self.retrieval_top_k}")
        if self.retrieval is None:
            raise InputError(f"localisation needs --retrieval: an hloc pairs file (each "
                             f"query's retrieved database images), or {ORACLE} to choose the "
                             "map fragments by the ground-truth pose (an upper bound of "
                             "retrieval, not a localisation result)")
        if self.retrieval != ORACLE and not Path(self.retrieval).is_file():
            raise InputError(f"--retrieval {self.retrieval}: no such pairs file (give an "
                             f"hloc pairs file, or {ORACLE} for the ground-truth overlap)")
