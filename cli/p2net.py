"""`p2net-train` and `p2net-eval`: thin wrappers around p2net.train, p2net.evaluate and
p2net.localize (cli/p2net_train.py is the torchrun entry of p2net-train)."""

from __future__ import annotations

import importlib.util
import json
import logging
import sys
from pathlib import Path

import click

import p2data
from p2data_cli.common import (
    EXIT_BAD_INPUT,
    ListCommand,
    fail_cleanly,
    list_option,
    setup_logging,
    split_list,
    verbosity_options,
)

if importlib.util.find_spec("torch") is not None:
    # the trainer's configs hold the defaults the help shows (an ImportError here is a bug
    # of ours and keeps its traceback)
    from p2net.eval.evaluate import EvalConfig
    from p2net.eval.localize import LocalizeConfig
    from p2net.train.config import TRAIN_PRESETS, TrainConfig

    _NO_TORCH = False
else:  # p2data installed without the train extra
    TRAIN_PRESETS, TrainConfig, EvalConfig, LocalizeConfig = {}, None, None, None
    _NO_TORCH = True

TORCH_MISSING = ("p2net-train and p2net-eval need PyTorch, an optional extra of p2data: "
                 "pip install torch==2.13.0 'p2data[train]' (torch first: the CPU build; a "
                 "plain torch requirement may pull a multi-GB CUDA build)")

CTX = {"help_option_names": ["-h", "--help"]}
log = logging.getLogger(__name__)


#: p2net-train flags that set fields of the composed configs (flag dest -> config key).
#: Their defaults live in the configs (shown in --help as "[config]"), never here.
TRAIN_FLAGS = {
    "width": "model.point_width", "first_voxel": "model.first_voxel_m", "norm": "model.norm",
    "decoder": "model.decoder",
    "num_correspondences": "data.num_correspondences", "spacing": "data.spacing",
    "crop_px": "data.crop_px", "crop_points": "data.crop_points", "resize": "data.resize",
    "jitter": "data.jitter_m", "jitter_kind": "data.jitter_kind",
    "point_features": "data.point_features", "photometric": "data.photometric",
    "scale_jitter": "data.scale_jitter", "image_norm": "data.image_norm",
    "pixel_dilations": "model.pixel_dilations",
    "det_weight": "loss.det_weight", "det_negatives": "loss.det_negatives",
    "desc_divide_by_zeta": "loss.desc_divide_by_zeta",
    "safe_radius_scale": "loss.safe_radius_scale",
    "pixel_channels": "model.pixel_channels", "num_levels": "model.num_levels",
    "conv_radius": "model.conv_radius_voxels", "kp_extent": "model.kp_extent_voxels",
    "neighbor_limits": "model.neighbor_limits", "zeta": "loss.zeta", "margin": "loss.margin",
}
#: Config fields without a flag of their own, and where their value comes from.
DERIVED = {"model.descriptor_dim": "the last of --pixel-channels",
           "model.point_in_channels": "--point-features",
           "data.seed": "--seed"}
#: List flags of integers (flag dest -> config key).
INT_LISTS = ("model.pixel_dilations", "model.pixel_channels", "model.neighbor_limits")


def _need_torch() -> None:
    """Without PyTorch: one line with the install command, exit 2 (bad set-up, as bad
    input)."""
    if _NO_TORCH:
        click.echo(f"error: {TORCH_MISSING}", err=True)
        sys.exit(EXIT_BAD_INPUT)


def _default(key: str) -> str:
    """``[paper: 0.0001; cpu: 0.001; cpu-half: 0.001]``: a TrainConfig field's value in each
    preset (``model.x`` for the composed configs), for the help of its flag."""
    if TrainConfig is None:
        return ""
    values = {}
    for name in TRAIN_PRESETS:
        v = TrainConfig.from_preset(name, shards=("x",), out_dir=Path("."))
        for part in key.split("."):
            v = getattr(v, part)
        values[name] = v
    if len(set(map(str, values.values()))) == 1:
        return f"[default: {next(iter(values.values()))}]"
    return "[" + "; ".join(f"{k}: {v}" for k, v in values.items()) + "]"


def _eval_default(cls_name: str, field: str) -> str:
    cls = {"eval": EvalConfig, "localize": LocalizeConfig}[cls_name]
    return "" if cls is None else f"[default: {cls.__dataclass_fields__[field].default}]"


def _threshold_defaults() -> str:
    if EvalConfig is None:
        return ""
    from p2net.eval.metrics import Thresholds

    return ", ".join(f"{f}={v}" for f, v in vars(Thresholds()).items())


_THRESHOLDS = _threshold_defaults()


def _thresholds(ctx, param, values: tuple[str, ...]) -> tuple[tuple[str, object], ...]:
    """NAME=VALUE pairs of p2net.metrics.Thresholds, each VALUE of the field's type."""
    if not values:
        return ()
    from p2net.eval.metrics import Thresholds

    kinds = {k: type(v) for k, v in vars(Thresholds()).items()}
    out = []
    for v in split_list(ctx, param, values):
        name, sep, value = v.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or name not in kinds:
            raise click.BadParameter(f"{v!r}: give NAME=VALUE with NAME one of "
                                     f"{', '.join(kinds)}")
        try:
            out.append((name, _typed(kinds[name], value)))
        except ValueError:
            raise click.BadParameter(f"{v!r}: {name} takes a {kinds[name].__name__}") from None
    return tuple(out)


def _typed(kind: type, value: str):
    """``value`` as a ``kind`` (a bool from true/false/1/0/yes/no: bool("false") is True)."""
    if kind is bool:
        low = value.strip().lower()
        if low not in ("true", "false", "1", "0", "yes", "no"):
            raise ValueError(value)
        return low in ("true", "1", "yes")
    return kind(value)


def _weights(ctx, param, values: tuple[str, ...]) -> tuple[tuple[str, float], ...]:
    out = []
    for v in split_list(ctx, param, values):
        name, sep, w = v.partition("=")
        try:
            out.append((name.strip(), float(w)))
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            raise click.BadParameter(f"{v!r}: give SOURCE=WEIGHT, e.g. synthetic=2")
    return tuple(out)


@click.command(cls=ListCommand, context_settings=CTX)
@click.version_option(p2data.__version__, prog_name="p2net-train")
@list_option("--shards", required=True,
             help="Training shards: .h5 files, folders, globs (quoted) or a manifest.json.")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), default=None,
              help="Run folder: checkpoints (*.pt), metrics.jsonl, config.json [default: "
                   "out/run-PRESET].")
@list_option("--val-shards",
             help="Validation shards (never the training frames, never the test split) "
                  "[default: none: no validation].")
@click.option("--val-every", type=int, default=None, metavar="N",
              help=f"Validate every N steps (and at the last step) {_default('val_every')}.")
@click.option("--source-weight", "source_weights", multiple=True, callback=_weights,
              metavar="SOURCE=W",
              help="Sampling weight of a source (repeatable): each step draws its item from "
                   "SOURCE with probability W / sum (synthetic, tum, 7scenes, folder, ...; "
                   "absent sources weigh 1) [default: every item once per epoch].")
@click.option("--allow-test-shards", is_flag=True, default=None,
              help="Train or validate on test-split shards anyway (refused without it; "
                   "recorded in config.json): the scores on them are then no test scores.")
@click.option("--preset", type=click.Choice(["cpu", "cpu-half", "transfer", "paper"]),
              default=None,
              help="Named recipe (cpu: <= 20 min on 2 cores, on shards of `p2data "
                   "build-pairs --preset cpu` (2.5 cm); cpu-half: the earlier half-resolution "
                   "one; transfer: the cpu network for bench/synthetic_recipe.sh, keeping a "
                   "checkpoint every 550 steps; paper: the full recipe for a GPU); flags "
                   "override it; every value goes to config.json [default: by the shards and "
                   "the device, said in the log: cpu on 2.5 cm shards, paper on a GPU, "
                   "cpu-half on 1.5 cm shards without one].")
@click.option("--epochs", type=int, default=None,
              help=f"Passes over the training shards {_default('epochs')}.")
@click.option("--steps", type=int, default=None,
              help=f"Stop after N optimiser steps {_default('steps')}.")
@click.option("--batch-size", type=int, default=None,
              help=f"Items per step and process {_default('batch_size')}.")
@click.option("--lr", type=float, default=None,
              help=f"Adam's learning rate {_default('lr')}.")
@click.option("--lr-decay-steps", type=int, default=None,
              help=f"lr x 0.1 over this many steps (exponential, per step) "
                   f"{_default('lr_decay_steps')}.")
@click.option("--constant-lr", is_flag=True, help="No learning-rate decay.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None,
              help=f"auto: CUDA when there is one {_default('device')}.")
@click.option("--seed", type=int, default=None,
              help=f"Seeds the weights, the data order and every sample {_default('seed')}.")
@click.option("--resume", is_flag=True, help="Continue from OUT/last.pt (written at the end "
              "of every epoch and by --checkpoint-every / --checkpoint-minutes).")
@click.option("--tensorboard", is_flag=True, default=None,
              help="Also write loss, accuracy, learning rate, gradient norm and validation "
                   "metrics as TensorBoard scalars to OUT/tensorboard "
                   "(pip install 'p2data[tensorboard]').")
@click.option("--checkpoint-every", type=int, default=None, metavar="N",
              help=f"Also write OUT/last.pt every N steps {_default('checkpoint_every')}.")
@click.option("--keep-every", type=int, default=None, metavar="N",
              help=f"Also keep OUT/step-N.pt every N steps and at the last step, a learning "
                   f"curve from one run {_default('keep_every')}.")
@click.option("--checkpoint-minutes", type=float, default=None, metavar="M",
              help=f"Also write OUT/last.pt M minutes after the last one (0: off) "
                   f"{_default('checkpoint_minutes')}.")
@click.option("--overwrite", is_flag=True, help="Start again in a folder that holds a run.")
@click.option("--workers", type=int, default=None,
              help=f"DataLoader processes {_default('workers')}.")
@click.option("--crop", "crop_px", type=int, default=None,
              help=f"Random square image crops of SIZE px (the fragment stays whole) "
                   f"{_default('data.crop_px')}.")
@click.option("--crop-points/--whole-fragment", default=None,
              help=f"With --crop, also cut the fragment to the crop's view "
                   f"{_default('data.crop_points')}.")
@click.option("--resize", type=float, default=None,
              help=f"Image scale before cropping (0.5 = half resolution, K scaled) "
                   f"{_default('data.resize')}.")
@click.option("--width", type=int, default=None,
              help=f"First feature width of the point branch (doubling per level) "
                   f"{_default('model.point_width')}.")
@list_option("--pixel-channels", metavar="C,C,...",
             help=f"Channels of the pixel branch's layers (the last: the descriptor size) "
                  f"{_default('model.pixel_channels')}.")
@click.option("--num-levels", type=int, default=None,
              help=f"Levels of the point branch's pyramid {_default('model.num_levels')}.")
@click.option("--conv-radius", type=float, default=None,
              help=f"KPConv radius in first voxels {_default('model.conv_radius_voxels')}.")
@click.option("--kp-extent", type=float, default=None,
              help=f"KPConv kernel points' extent in first voxels "
                   f"{_default('model.kp_extent_voxels')}.")
@list_option("--neighbor-limits", metavar="N,N,...",
             help=f"Radius neighbours kept per pyramid level {_default('model.neighbor_limits')}.")
@click.option("--pixel-width", type=int, default=None,
              help="Scale the pixel branch: channels 32,32,64,64,128... times W/32 "
                   "(the descriptor stays 128) [default: the preset's channels].")
@click.option("--first-voxel", type=float, default=None,
              help=f"First pyramid voxel in metres (must equal the shards' voxel size) "
                   f"{_default('model.first_voxel_m')}.")
@click.option("--norm", type=click.Choice(["batch", "instance", "group", "none"]),
              default=None,
              help=f"Point-branch normalisation {_default('model.norm')}.")
@click.option("--decoder", type=click.Choice(["kpfcnn", "halving"]), default=None,
              help=f"Point-branch decoder (halving: the earlier layout, for ablations) "
                   f"{_default('model.decoder')}.")
@click.option("--correspondences", "num_correspondences", type=int, default=None,
              help=f"Correspondences sampled per item {_default('data.num_correspondences')}.")
@click.option("--spacing", type=float, default=None,
              help=f"Sampled correspondences at least this many safe radii apart (0: "
                   f"uniform) {_default('data.spacing')}.")
@click.option("--jitter", type=float, default=None,
              help=f"Point jitter per axis in metres: the sigma (gaussian) or the width a of "
                   f"U[0, a) (uniform) {_default('data.jitter_m')}.")
@click.option("--jitter-kind", type=click.Choice(["gaussian", "uniform"]), default=None,
              help=f"Point jitter distribution (uniform: the official code's) "
                   f"{_default('data.jitter_kind')}.")
@click.option("--image-norm", type=click.Choice(["imagenet", "per-image"]), default=None,
              help=f"Input image normalisation: fixed ImageNet statistics, or each image's "
                   f"own mean and std (the official code's) {_default('data.image_norm')}.")
@click.option("--scale-jitter", type=float, default=None, metavar="S",
              help=f"Training images resized by a factor drawn log-uniformly from "
                   f"[1/(1+S), 1+S] (0: none) {_default('data.scale_jitter')}.")
@list_option("--pixel-dilations", metavar="D,D,...",
             help=f"Dilations of the pixel branch's layers {_default('model.pixel_dilations')}.")
@click.option("--point-features", type=click.Choice(["ones", "ones+rgb"]), default=None,
              help=f"Point-branch input: the paper's constant, or with colour "
                   f"{_default('data.point_features')}.")
@click.option("--photometric", type=float, default=None,
              help=f"Training-image augmentation strength s in [0, 1): brightness, contrast, "
                   f"saturation x [1-s, 1+s], Gaussian blur sigma in [0, 2s] px (0: none) "
                   f"{_default('data.photometric')}.")
@click.option("--det-weight", type=float, default=None,
              help=f"lambda of the detector loss; 0 = descriptor-only "
                   f"{_default('loss.det_weight')}.")
@click.option("--zeta", type=float, default=None,
              help=f"Scale of the circle loss {_default('loss.zeta')}.")
@click.option("--margin", type=float, default=None,
              help=f"Margin m of the circle loss {_default('loss.margin')}.")
@click.option("--weight-decay", type=float, default=None,
              help=f"Adam's weight decay {_default('weight_decay')}.")
@click.option("--grad-clip-value", type=float, default=None,
              help=f"Point-branch gradients clipped to +-this (0: off) "
                   f"{_default('grad_clip_value')}.")
@click.option("--log-every", type=int, default=None,
              help=f"Steps between metrics.jsonl lines {_default('log_every')}.")
@click.option("--val-pairs", type=int, default=None, metavar="N",
              help="Validate on at most N pairs, evenly spread over --val-shards "
                   "[default: all].")
@click.option("--val-every-epochs", type=int, default=None,
              help=f"Also validate at the end of every N epochs {_default('val_every_epochs')}.")
@click.option("--fixed-samples", is_flag=True, default=None,
              help="Reuse epoch 0's crops and samples every epoch (an overfitting check).")
@click.option("--det-warmup-epochs", type=float, default=None, metavar="E",
              help=f"Train the descriptors alone for the first E epochs (fractions count), "
                   f"then add the detector loss {_default('det_warmup_epochs')}.")
@click.option("--desc-divide-by-zeta/--no-desc-divide-by-zeta", default=None,
              help=f"Divide the circle loss by its scale zeta before adding the detector "
                   f"loss (the official code) {_default('loss.desc_divide_by_zeta')}.")
@click.option("--safe-radius-scale", type=float, default=None,
              help=f"The circle loss's negatives lie farther than this times the shard's "
                   f"safe radii {_default('loss.safe_radius_scale')}.")
@click.option("--det-negatives", type=click.Choice(["sampled", "full"]), default=None,
              help=f"Hardest negatives of the detector loss among the sampled "
                   f"correspondences or over the whole image and fragment "
                   f"{_default('loss.det_negatives')}.")
@verbosity_options
@fail_cleanly
def train_main(verbose: int, quiet: int, preset: str | None, pixel_width: int | None,
               constant_lr: bool, **kw) -> None:
    """Train P2-Net from p2data shards."""
    _need_torch()
    setup_logging(verbose, quiet)
    from p2net.model.pixel import scaled_channels
    from p2net.train import train
    from p2net.train.config import TrainConfig, choose_preset

    overrides = {TRAIN_FLAGS.get(k, k): v for k, v in kw.items()
                 if v is not None and v != ()}
    for key in INT_LISTS:
        if key in overrides:
            try:
                overrides[key] = tuple(int(d) for d in overrides[key])
            except ValueError:
                flag = "--" + next(k for k, v in TRAIN_FLAGS.items() if v == key).replace(
                    "_", "-")
                raise click.BadParameter("give integers, e.g. 1,1,2,4",
                                         param_hint=flag) from None
    if pixel_width is not None:
        overrides["model.pixel_channels"] = scaled_channels(pixel_width)
    if constant_lr:
        overrides["lr_decay_steps"] = None
    overrides["shards"] = tuple(kw["shards"])
    overrides["val_shards"] = tuple(kw["val_shards"])
    if preset is None:
        preset, why = choose_preset(overrides["shards"], overrides.get("device", "auto"))
        log.info("no --preset: %s", why)
    if overrides.get("out_dir") is None:
        overrides["out_dir"] = Path(f"out/run-{preset}")
        log.info("no --out: the run goes to %s", overrides["out_dir"])
    last = train(TrainConfig.from_preset(preset, **overrides))
    click.echo(f"checkpoint: {last}")


@click.command(cls=ListCommand, context_settings=CTX)
@click.version_option(p2data.__version__, prog_name="p2net-eval")
@list_option("--shards", required=True,
             help="Evaluation shards (files, folders, globs, a manifest); with --localize: "
                  "the query shards (test split).")
@click.option("--checkpoint", type=click.Path(path_type=Path, exists=True, dir_okay=False),
              default=None, help="A *.pt written by p2net-train [default: none: score only "
                                 "--features].")
@click.option("--features", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Score any method's keypoints and descriptors from this HDF5 file "
                   "(layout: docs/format.md, 'Features files') [default: none].")
@click.option("--export-features", type=click.Path(path_type=Path, dir_okay=False),
              default=None, help="Write the trained model's features to this file "
                                 "[default: none].")
@click.option("--keypoints", type=int, default=None,
              help="K per image and fragment [default: none: --keypoint-share of the "
                   "input image's pixels].")
@click.option("--keypoint-share", type=float, default=None, metavar="S",
              help=f"Without --keypoints: K = S x the pixels of the image the keypoints "
                   f"are found in (the network's input; a features file's: the shard's "
                   f"image), the same K for the fragment "
                   f"{_eval_default('eval', 'keypoint_share')}.")
@click.option("--results", "out", type=click.Path(path_type=Path, dir_okay=False),
              default=None, help="Write every result to this JSON file [default: none: "
                                 "the table only].")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None,
              help=f"auto: CUDA when there is one {_eval_default('eval', 'device')}.")
@click.option("--compare-untrained", is_flag=True,
              help="Also evaluate the same network with its initial weights.")
@click.option("--max-pairs", type=int, default=None,
              help="Evaluate at most N pairs [default: all].")
@click.option("--resize", type=float, default=None,
              help="Image scale [default: the one the checkpoint was trained at].")
@click.option("--workers", type=int, default=None,
              help=f"DataLoader processes {_eval_default('eval', 'workers')}.")
@click.option("--precision", type=click.Choice(["fp32", "bf16"]), default=None,
              help=f"Network inference precision {_eval_default('eval', 'precision')}.")
@click.option("--localize", is_flag=True,
              help="Visual localisation: each image of --shards against the fragments of "
                   "--map-shards, PnP-RANSAC; median errors and 5 cm / 5 deg recall.")
@list_option("--map-shards", help="With --localize: the map's shards (training split) "
             "[default: none; required there].")
@click.option("--map-fragments", type=int, default=None,
              help=f"With --localize and the oracle retrieval: candidate map fragments per "
                   f"query {_eval_default('localize', 'map_fragments')}.")
@click.option("--retrieval", default=None, metavar="PAIRS.txt|oracle",
              help="With --localize (required there): the map candidates of each query: the "
                   "fragments holding its retrieved database images in an hloc pairs file "
                   "(`query database` image names per line, relative to the scene), or "
                   "`oracle`: those the ground-truth pose overlaps most (an upper bound of "
                   "retrieval) [default: none: required].")
@click.option("--max-queries", type=int, default=None,
              help="With --localize: localise at most N query images [default: all].")
@click.option("--retrieval-top-k", type=int, default=None,
              help=f"With --retrieval PAIRS.txt: retrieved database images used per query "
                   f"{_eval_default('localize', 'retrieval_top_k')}.")
@click.option("--seed", type=int, default=None,
              help=f"Seed of the random-keypoint baseline {_eval_default('eval', 'seed')}.")
@click.option("--threshold", "thresholds", multiple=True, callback=_thresholds,
              metavar="NAME=VALUE",
              help=f"Set a threshold of the metrics (repeatable) [defaults: {_THRESHOLDS}].")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@verbosity_options
@fail_cleanly
def eval_main(verbose: int, quiet: int, as_json: bool, localize: bool, **kw) -> None:
    """Evaluate a P2-Net checkpoint or any method's features file: FMR, inlier ratio,
    repeatability, recall, RR, loc; or localise test images against training fragments."""
    _need_torch()
    setup_logging(verbose, quiet)
    kw = {k: v for k, v in kw.items() if v is not None and v != ()}  # defaults: configs
    kw["shards"] = tuple(kw["shards"])
    if "thresholds" in kw:
        from p2net.eval.metrics import Thresholds

        kw["thresholds"] = Thresholds(**dict(kw["thresholds"]))
    map_opts = {k: kw.pop(k) for k in ("map_shards", "map_fragments", "retrieval",
                                       "retrieval_top_k", "max_queries") if k in kw}
    if localize:
        from p2net.eval.localize import LocalizeConfig
        from p2net.eval.localize import localize as run
        from p2net.eval.tables import format_localization_table

        for k in ("max_pairs", "workers", "export_features", "seed"):
            if kw.pop(k, None) is not None:
                raise click.UsageError(f"--{k.replace('_', '-')} does not apply to --localize")
        queries = kw.pop("shards")
        res = run(LocalizeConfig(queries=queries, map_shards=tuple(
            map_opts.pop("map_shards", ())), **map_opts, **kw))
        click.echo(json.dumps({k: res[k] for k in ("summary", "training_overlap",
                                                    "retrieval", "retrieval_kind")}, indent=1)
                   if as_json else format_localization_table(res))
        return
    if map_opts:
        raise click.UsageError("--map-shards, --map-fragments, --retrieval and "
                               "--max-queries need --localize")
    from p2net.eval.evaluate import EvalConfig, evaluate
    from p2net.eval.tables import format_table

    res = evaluate(EvalConfig(**kw))
    click.echo(json.dumps({k: res[k] for k in ("summary", "training_overlap")}, indent=1)
               if as_json else format_table(res))
