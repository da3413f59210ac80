"""`p2net-train`'s configuration: named recipes (presets) and the frozen TrainConfig that
composes the model, data and loss configs with the optimisation."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path

from p2data.errors import InputError
from p2data.fields import content_field, record_field, run_field
from p2net.data.config import POINT_FEATURES, DataConfig
from p2net.model.config import ModelConfig
from p2net.model.pyramid import SLIM_NEIGHBOR_LIMITS

#: How the circle loss treats masked negatives (LossConfig.masked_negatives).
MASKED_NEGATIVES = ("dropped", "official")
#: The detector loss's hardest negative (LossConfig.det_hardest).
DET_HARDEST = ("max", "mean")

CPU_PIXEL_CHANNELS = (16, 16, 32, 32, 64, 64, 64, 64, 128)
#: The training accuracy below which a finished run is said to have stalled
#: (p2net.train.health; docs/p2net.md, "A run that stalls").
HEALTH_MIN_ACCURACY = 0.5

#: The cpu preset's network where it is not the official one (docs/p2net.md, "Where this
#: differs from the official code"): every pixel convolution with a bias, the slim point
#: branch (one resnet block a level, KPConv divided by the neighbour count) and its
#: neighbour caps.
_CPU_NETWORK = {"model.pixel_bias": "all", "model.point_layout": "slim",
                "model.neighbor_limits": SLIM_NEIGHBOR_LIMITS}
#: The cpu preset's values (the transfer preset is the same network and regime).
_CPU = {"model.point_width": 32, "model.pixel_channels": CPU_PIXEL_CHANNELS,
        "data.resize": 0.25, "model.first_voxel_m": 0.025, "lr": 1e-3,
        # x0.1 per 16,000 steps: at 5000 steps the rate is still half its start (x0.1 per
        # 2000, the earlier value, had cut it to 0.3 %); 3 seeds each on far views, IR 0.637
        # against 0.526 (docs/p2net.md, "Which recipe ships as `cpu`")
        "lr_decay_steps": 16000, "steps": 5000, "val_every": 500, **_CPU_NETWORK,
        # fragment keypoints spread (no two within 1.5 first voxels before the rest) and off
        # the fragment's cut: the official ranking crowds them where the 3D score is high
        # (docs/p2net.md, "What the detector's score knows"); evaluation only
        "model.nms_3d_m": 0.0375, "model.min_neighbor_fraction": 0.9}

#: Named recipes of `p2net-train`: every field they set is printed in config.json and any
#: flag overrides it. Dotted keys set fields of the composed configs.
TRAIN_PRESETS: dict[str, dict] = {
    # The paper's network and regime, for a GPU: full widths, full 480x640 images, whole
    # fragments, Adam 1e-4 with the official code's decay, 20 epochs, and the official
    # code's choices where it departs from our defaults (docs/p2net.md, "Where this differs
    # from the official code"): the circle loss over zeta, descriptors alone for the first
    # epoch, then both (the official --loss_mode Ours at --switch_epoch 1), the official
    # circle loss's masked negatives and its detector loss's mean of the two directions'
    # hardest negatives, each image standardised by its own statistics, U[0, 5 mm) point
    # jitter, biases only in the point branch.
    "paper": {"val_every": 5000, "loss.desc_divide_by_zeta": True, "det_warmup_epochs": 1.0,
              "loss.masked_negatives": "official", "loss.det_hardest": "mean",
              "data.image_norm": "per-image", "data.jitter_kind": "uniform",
              "model.norm": "none"},
    # What a laptop runs in <= 20 minutes on 2 cores, the best of the recipes measured on
    # views far from the training ones (docs/benchmarks-history.md, "Test views far from the
    # training views"): quarter-resolution images (K scaled), a 2.5 cm pyramid (shards built
    # with --voxel-size 0.025), whole fragments, narrow branches, a larger learning rate,
    # 5000 steps of ~0.25 s (what 20 idle minutes on 2 cores hold since issue 43's faster
    # step; bench/learn_bench.py --calibrate; docs/benchmarks.md, "Learning on views far from
    # the training views", for what it reaches).
    "cpu": _CPU,
    # The synthetic-only transfer recipe (bench/synthetic_recipe.sh; docs/benchmarks-history.md,
    # "Transfer"): the cpu network and regime trained on varied synthetic rooms, with
    # checkpoints kept every 550 steps for its learning curve. Of the mixes measured, the one
    # that scores best per CPU hour on a source the run never saw.
    # Its decay is the one it was measured with (x0.1 per 2000 steps, cpu's before issue 51).
    "transfer": {**_CPU, "lr_decay_steps": 2000, "steps": 2200, "val_every": 550,
                 "keep_every": 550},
    # The cpu preset before it: half-resolution images on 1.5 cm shards, 320 steps of ~3 s
    # (510 steps in the same 20 minutes after the faster step). Kept for comparison.
    "cpu-half": {"model.point_width": 32, "model.pixel_channels": CPU_PIXEL_CHANNELS,
                 "data.resize": 0.5, "lr": 1e-3, "lr_decay_steps": 2000, "steps": 320,
                 "val_every": 80, **_CPU_NETWORK},
}


#: Seconds a step of each preset takes on 2 CPU cores (docs/benchmarks.md, "Trainer"), for
#: the time a run on a CPU is expected to take. `cpu` and `transfer`: bench/learn_bench.py
#: --calibrate on real TUM shards, data loading included (0.249 s, 2 idle cores, issue 43).
#: `paper` was measured (5 steps, median 23.9 s) and `cpu-half` (2.35 s) before issue 43's
#: faster step, on a machine about 2x slower than the one that measured `cpu`, so their
#: estimates err long, not short.
CPU_SECONDS_PER_STEP = {"paper": 24.0, "cpu": 0.25, "transfer": 0.25, "cpu-half": 2.35}


def choose_preset(shards: tuple[str, ...], device: str = "auto") -> tuple[str, str]:
    """The recipe `p2net-train` runs when no ``--preset`` is given, and why: on a GPU the
    paper's (on 1.5 cm shards); without one the CPU recipe that fits the shards' voxel:
    ``cpu`` on 2.5 cm shards (``p2data build-pairs --preset cpu``), ``cpu-half`` on the
    1.5 cm shards of build-pairs' default preset. Shards of another voxel get the paper's
    configuration (the Dataset then names the mismatch and the remedies)."""
    from p2data.schema import ShardReader, resolve_shards

    paths = resolve_shards(list(shards))
    with ShardReader(paths[0]) as r:
        voxel = (r.attrs.get("config") or {}).get("voxel_size_m")
    gpu = device == "cuda" or (device == "auto" and _cuda())
    at = f"{paths[0]} holds {voxel:g} m fragments" if voxel is not None else \
        f"{paths[0]} records no voxel size"
    if voxel is not None and abs(voxel - 0.025) < 1e-9:
        return "cpu", f"{at}: the cpu recipe (quarter-resolution images; ~20 min on 2 cores)"
    if gpu:
        return "paper", f"a GPU and {at}: the paper's recipe"
    if voxel is not None and abs(voxel - 0.015) < 1e-9:
        return "cpu-half", (
            f"no GPU and {at}: the cpu-half recipe (half-resolution images; ~20 min on 2 "
            f"cores); the better CPU recipe is --preset cpu on shards of `p2data build-pairs "
            f"--preset cpu`; --preset paper is the paper's (about "
            f"{CPU_SECONDS_PER_STEP['paper']:g} s a step on 2 cores: days for its 20 epochs)")
    return "paper", f"{at}: no recipe is measured at that voxel; the paper's configuration"


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()


@dataclass(frozen=True)
class LossConfig:
    """The P2-Loss (p2net.train.losses; each field's help says what it is)."""

    zeta: float = content_field(10.0, help="Scale zeta of the circle loss.")
    margin: float = content_field(0.2, help="Margin m of the circle loss.")
    desc_divide_by_zeta: bool = content_field(
        False, cli="switch",
        help="Divide the circle loss by its scale zeta before adding the detector loss (the "
             "official loss_p2net.py).")
    det_weight: float = content_field(
        1.0, help="lambda of the detector loss; 0 = descriptor-only training.")
    det_negatives: str = content_field(
        "sampled", choices=("sampled", "full"),
        help="Hardest negatives of the detector loss among the step's other sampled "
             "correspondences or over the whole image and fragment, outside the safe radii.")
    safe_radius_scale: float = content_field(
        1.0,
        help="The circle loss's negatives lie at least this times the shard's safe radii R_P, "
             "R_I from the anchor's correspondence (1: the shard's, the official values).")
    masked_negatives: str = content_field(
        "dropped", choices=MASKED_NEGATIVES,
        help="The circle loss's masked entries (the positive, the samples inside the safe "
             "radii): official (about exp(0) = 1 each in the negatives' sum, as "
             "loss_p2net.py's neg_mat = dist_mat - 128 * mask) or dropped (left out).")
    det_hardest: str = content_field(
        "max", choices=DET_HARDEST,
        help="The detector loss's hardest negative: mean of the two directions' (the "
             "official detector_loss) or their max.")

    def __post_init__(self) -> None:
        if self.masked_negatives not in MASKED_NEGATIVES:
            raise InputError(f"masked_negatives must be one of {', '.join(MASKED_NEGATIVES)}, "
                             f"got {self.masked_negatives!r}")
        if self.det_hardest not in DET_HARDEST:
            raise InputError(f"det_hardest must be one of {', '.join(DET_HARDEST)}, got "
                             f"{self.det_hardest!r}")
        if self.det_negatives not in ("sampled", "full"):
            raise InputError(f"det_negatives must be sampled or full, got {self.det_negatives}")
        if not self.safe_radius_scale > 0:
            raise InputError(f"safe_radius_scale must be > 0, got {self.safe_radius_scale}")


@dataclass(frozen=True)
class TrainConfig:
    """`p2net-train`: the model, data and loss configs plus the optimisation (each field's
    help says what it is: ``p2net-train --help`` prints them with every preset's value)."""

    shards: tuple[str, ...] = content_field(
        cli="list", help="Training shards: .h5 files, folders, globs (quoted) or a "
                         "manifest.json.")
    out_dir: Path = run_field(
        flag="--out", help="Run folder: checkpoints (*.pt), metrics.jsonl, config.json "
                           "[default: out/run-PRESET].")
    val_shards: tuple[str, ...] = content_field(
        (), cli="list",
        help="Validation shards (never the training frames, never the test split) [default: "
             "none: no validation].")
    model: ModelConfig = content_field(ModelConfig(), cli="nested")
    data: DataConfig = content_field(DataConfig(), cli="nested")
    loss: LossConfig = content_field(LossConfig(), cli="nested")
    preset: str | None = record_field(
        None, choices=("cpu", "cpu-half", "transfer", "paper"),
        help="Named recipe (cpu: <= 20 min on 2 cores, on shards of `p2data build-pairs "
             "--preset cpu` (2.5 cm); cpu-half: the earlier half-resolution one; transfer: the "
             "cpu network for bench/synthetic_recipe.sh, keeping a checkpoint every 550 steps; "
             "paper: the full recipe for a GPU); flags override it; every value goes to "
             "config.json [default: by the shards and the device, said in the log: cpu on 2.5 "
             "cm shards, paper on a GPU, cpu-half on 1.5 cm shards without one].")
    epochs: int = content_field(20, help="Passes over the training shards.")
    steps: int | None = content_field(None, help="Stop after N optimiser steps.")
    batch_size: int = content_field(1, help="Items per step and process.")
    lr: float = content_field(1e-4, help="Adam's learning rate.")
    lr_decay_steps: int | None = content_field(
        240000, help="lr x 0.1 over this many steps (exponential, per step; the official "
                     "code: 240,000).")
    weight_decay: float = content_field(0.0, help="Adam's weight decay.")
    grad_clip_value: float = content_field(
        100.0, help="Point-branch gradients clipped to +-this (the official code: 100; 0: "
                    "off).")
    det_warmup_epochs: float = content_field(
        0.0, metavar="E",
        help="Train the descriptors alone for the first E epochs (fractions count), then add "
             "the detector loss (the official code's switch_epoch: 1).")
    device: str = run_field("auto", choices=("auto", "cpu", "cuda"),
                            help="auto: CUDA when there is one.")
    seed: int = content_field(0, help="Seeds the weights, the data order and every sample.")
    resume: bool = run_field(
        False, cli="flag",
        help="Continue from OUT/last.pt (written at the end of every epoch and by "
             "--checkpoint-every / --checkpoint-minutes).")
    overwrite: bool = run_field(
        False, cli="flag",
        help="Start again in a folder that holds a run (otherwise refused, so a run is "
             "never replaced by accident).")
    checkpoint_every: int | None = run_field(
        None, metavar="N", help="Also write OUT/last.pt every N steps.")
    keep_every: int | None = run_field(
        None, metavar="N",
        help="Also keep OUT/step-N.pt every N steps and at the last step, a learning curve "
             "from one run.")
    checkpoint_minutes: float | None = run_field(
        5.0, metavar="M",
        help="Also write OUT/last.pt M minutes after the last one (0: off): a kill loses at "
             "most that, not an epoch.")
    workers: int = run_field(0, help="DataLoader processes.")
    log_every: int = run_field(1, help="Steps between metrics.jsonl lines.")
    val_every: int | None = run_field(
        None, metavar="N", help="Validate every N steps (and at the last step).")
    val_every_epochs: int = run_field(1, help="Also validate at the end of every N epochs.")
    val_pairs: int | None = content_field(
        None, metavar="N",
        help="Validate on at most N pairs, evenly spread over --val-shards [default: all].")
    allow_test_shards: bool = record_field(
        False, cli="flag",
        help="Train or validate on test-split shards anyway (refused without it; recorded in "
             "config.json): the scores on them are then no test scores.")
    source_weights: tuple[tuple[str, float], ...] = content_field(
        (), cli="pairs", flag="--source-weight", metavar="SOURCE=W",
        help="Sampling weight of a source (repeatable): each step draws its item from SOURCE "
             "with probability W / sum (synthetic, tum, 7scenes, folder, ...; absent sources "
             "weigh 1) [default: every item once per epoch].")
    tensorboard: bool = run_field(
        False, cli="flag",
        help="Also write loss, accuracy, learning rate, gradient norm and validation metrics "
             "as TensorBoard scalars to OUT/tensorboard (pip install 'p2data[tensorboard]').")
    fixed_samples: bool = content_field(
        False, cli="flag",
        help="Reuse epoch 0's crops and samples every epoch (an overfitting check).")
    health_min_accuracy: float = run_field(
        HEALTH_MIN_ACCURACY, metavar="A",
        help="Warn at the end when the descriptors' training accuracy (mean of the last 5 % "
             "of steps) is below A: a run that stalled (docs/p2net.md, \"A run that "
             "stalls\"); 0: never.")

    def __post_init__(self) -> None:
        if not self.shards:
            raise InputError("give at least one training shard (--shards)")
        for name in ("epochs", "batch_size", "log_every"):
            if getattr(self, name) < 1:
                raise InputError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.det_warmup_epochs < 0:
            raise InputError(f"det_warmup_epochs must be >= 0, got {self.det_warmup_epochs}")
        if self.checkpoint_minutes == 0:  # 0: no time interval, as None
            object.__setattr__(self, "checkpoint_minutes", None)
        if self.checkpoint_minutes is not None and not self.checkpoint_minutes > 0:
            raise InputError(f"checkpoint_minutes must be > 0, got {self.checkpoint_minutes}")
        for name in ("steps", "lr_decay_steps", "checkpoint_every", "keep_every", "val_every",
                     "val_pairs"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise InputError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.resume and self.overwrite:
            raise InputError("--resume and --overwrite exclude each other")
        object.__setattr__(self, "source_weights", tuple(
            (str(k), float(v)) for k, v in (self.source_weights.items()
                                            if isinstance(self.source_weights, dict)
                                            else self.source_weights)))
        if any(w < 0 for _, w in self.source_weights) or (
                self.source_weights and not sum(w for _, w in self.source_weights) > 0):
            raise InputError(f"source weights must be >= 0 with a positive sum, got "
                             f"{dict(self.source_weights)}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise InputError(f"device must be auto, cpu or cuda, got {self.device!r}")
        if POINT_FEATURES[self.data.point_features] != self.model.point_in_channels:
            raise InputError(f"point_features {self.data.point_features!r} gives "
                             f"{POINT_FEATURES[self.data.point_features]} input channels, the "
                             f"model takes {self.model.point_in_channels}")

    @classmethod
    def from_preset(cls, name: str | None, **overrides) -> TrainConfig:
        """A preset's values, then ``overrides`` (flat fields or dotted ``model.x`` keys).

        ``data.point_features`` also sets the model's input channels.
        """
        if name is not None and name not in TRAIN_PRESETS:
            raise InputError(f"unknown preset {name!r}; choose one of "
                             f"{', '.join(TRAIN_PRESETS)}")
        values = {**(TRAIN_PRESETS[name] if name else {}), **overrides}
        nested: dict[str, dict] = {"model": {}, "data": {}, "loss": {}}
        flat = {"preset": name}
        for k, v in values.items():
            head, _, tail = k.partition(".")
            if tail:
                if head not in nested:
                    raise InputError(f"unknown config group {head!r} in {k!r}")
                nested[head][tail] = v
            else:
                flat[k] = v
        if "point_features" in nested["data"]:
            nested["model"].setdefault("point_in_channels",
                                       POINT_FEATURES[nested["data"]["point_features"]])
        return cls(model=ModelConfig(**nested["model"]), data=DataConfig(**nested["data"]),
                   loss=LossConfig(**nested["loss"]), **flat)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["out_dir"] = str(self.out_dir)
        d["shards"], d["val_shards"] = list(self.shards), list(self.val_shards)
        d["model"] = self.model.to_dict()
        return d

    def data_config(self, train: bool) -> DataConfig:
        """The training items (seeded by ``seed``), or validation items: no jitter, no
        photometric augmentation, another seed."""
        if train:
            return replace(self.data, seed=self.seed)
        return replace(self.data, seed=self.seed + 1, jitter_m=0.0, photometric=0.0,
                       scale_jitter=0.0)
