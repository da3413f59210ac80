"""`p2net-train` and `p2net-eval`: thin wrappers around p2net.train, p2net.evaluate and
p2net.localize (cli/p2net_train.py is the torchrun entry of p2net-train)."""

from __future__ import annotations

import json
from pathlib import Path

import click

import p2data
from cli.common import MultiValueOption, fail_cleanly, setup_logging, verbosity_options

CTX = {"help_option_names": ["-h", "--help"]}


#: p2net-train flags that set fields of the composed configs (flag dest -> config key).
#: Their defaults live in the configs (shown in --help as "[config]"), never here.
TRAIN_FLAGS = {
    "width": "model.point_width", "first_voxel": "model.first_voxel_m", "norm": "model.norm",
    "decoder": "model.decoder",
    "num_correspondences": "data.num_correspondences", "spacing": "data.spacing",
    "crop_px": "data.crop_px", "crop_points": "data.crop_points", "resize": "data.resize",
    "jitter": "data.jitter_sigma_m", "point_features": "data.point_features",
    "photometric": "data.photometric",
    "det_weight": "loss.det_weight", "det_negatives": "loss.det_negatives",
}


def _weights(ctx, param, values: tuple[str, ...]) -> tuple[tuple[str, float], ...]:
    out = []
    for v in values:
        name, sep, w = v.partition("=")
        try:
            out.append((name.strip(), float(w)))
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            raise click.BadParameter(f"{v!r}: give SOURCE=WEIGHT, e.g. synthetic=2")
    return tuple(out)


@click.command(context_settings=CTX)
@click.version_option(p2data.__version__, prog_name="p2net-train")
@click.option("--shards", cls=MultiValueOption, required=True,
              help="Training shards: .h5 files, folders, globs or a manifest.json (several "
                   "after one --shards, or repeated).")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), required=True,
              help="Run folder: checkpoints (*.pt), metrics.jsonl, config.json.")
@click.option("--val-shards", cls=MultiValueOption,
              help="Validation shards (never the training frames, never the test split).")
@click.option("--val-every", type=int, default=None, metavar="N",
              help="Validate every N steps (and at the last step) [preset: cpu 500, "
                   "cpu-half 80, paper 5000; none: at the end of each epoch].")
@click.option("--source-weight", "source_weights", multiple=True, callback=_weights,
              metavar="SOURCE=W",
              help="Sampling weight of a source (repeatable): each step draws its item from "
                   "SOURCE with probability W / sum (synthetic, tum, 7scenes, folder, ...; "
                   "absent sources weigh 1) [default: every item once per epoch].")
@click.option("--allow-test-shards", is_flag=True, default=None,
              help="Train or validate on test-split shards anyway (refused without it; "
                   "recorded in config.json): the scores on them are then no test scores.")
@click.option("--preset", type=click.Choice(["cpu", "cpu-half", "paper"]), default=None,
              help="Named recipe (cpu: <= 20 min on 2 cores, on shards of `p2data "
                   "build-pairs --preset cpu` (2.5 cm); cpu-half: the earlier half-resolution "
                   "one; paper: the full recipe for a GPU); flags override it; every value "
                   "goes to config.json.")
@click.option("--epochs", type=int, default=None)
@click.option("--steps", type=int, default=None, help="Stop after N optimiser steps.")
@click.option("--batch-size", type=int, default=None)
@click.option("--lr", type=float, default=None)
@click.option("--lr-decay-steps", type=int, default=None,
              help="lr x 0.1 over this many steps (exponential, per step).")
@click.option("--constant-lr", is_flag=True, help="No learning-rate decay.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None)
@click.option("--seed", type=int, default=None)
@click.option("--resume", is_flag=True, help="Continue from OUT/last.pt (written at the end "
              "of every epoch and by --checkpoint-every / --checkpoint-minutes).")
@click.option("--tensorboard", is_flag=True, default=None,
              help="Also write loss, accuracy, learning rate, gradient norm and validation "
                   "metrics as TensorBoard scalars to OUT/tensorboard "
                   "(pip install 'p2data[tensorboard]').")
@click.option("--checkpoint-every", type=int, default=None, metavar="N",
              help="Also write OUT/last.pt every N steps.")
@click.option("--checkpoint-minutes", type=float, default=None, metavar="M",
              help="Also write OUT/last.pt M minutes after the last one (0: off) [config: 5].")
@click.option("--overwrite", is_flag=True, help="Start again in a folder that holds a run.")
@click.option("--workers", type=int, default=None, help="DataLoader processes.")
@click.option("--crop", "crop_px", type=int, default=None,
              help="Random square image crops of SIZE px (the fragment stays whole).")
@click.option("--crop-points/--whole-fragment", default=None,
              help="With --crop, also cut the fragment to the crop's view.")
@click.option("--resize", type=float, default=None,
              help="Image scale before cropping (0.5 = half resolution, K scaled).")
@click.option("--width", type=int, default=None,
              help="First feature width of the point branch (doubling per level).")
@click.option("--pixel-width", type=int, default=None,
              help="Scale the pixel branch: channels 32,32,64,64,128... times W/32 "
                   "(the descriptor stays 128).")
@click.option("--first-voxel", type=float, default=None,
              help="First pyramid voxel in metres (must equal the shards' voxel size).")
@click.option("--norm", type=click.Choice(["batch", "instance", "group"]), default=None,
              help="Point-branch normalisation.")
@click.option("--decoder", type=click.Choice(["kpfcnn", "halving"]), default=None,
              help="Point-branch decoder (halving: the earlier layout, for ablations).")
@click.option("--correspondences", "num_correspondences", type=int, default=None)
@click.option("--spacing", type=float, default=None,
              help="Sampled correspondences at least this many safe radii apart (0: "
                   "uniform).")
@click.option("--jitter", type=float, default=None, help="Point jitter sigma in metres.")
@click.option("--point-features", type=click.Choice(["ones", "ones+rgb"]), default=None,
              help="Point-branch input: the paper's constant, or with colour.")
@click.option("--photometric", type=float, default=None,
              help="Training-image augmentation strength s in [0, 1): brightness, contrast, "
                   "saturation x [1-s, 1+s], Gaussian blur sigma in [0, 2s] px (0: none).")
@click.option("--det-weight", type=float, default=None,
              help="lambda of the detector loss; 0 = descriptor-only.")
@click.option("--det-negatives", type=click.Choice(["sampled", "full"]), default=None)
@verbosity_options
@fail_cleanly
def train_main(verbose: int, quiet: int, preset: str | None, pixel_width: int | None,
               constant_lr: bool, **kw) -> None:
    """Train P2-Net from p2data shards."""
    setup_logging(verbose, quiet)
    from p2net.model.pixel import CHANNELS
    from p2net.train import TrainConfig, train

    overrides = {TRAIN_FLAGS.get(k, k): v for k, v in kw.items()
                 if v is not None and v != ()}
    if overrides.get("checkpoint_minutes") == 0:
        overrides["checkpoint_minutes"] = None
    if pixel_width is not None:
        overrides["model.pixel_channels"] = tuple(
            max(1, c * pixel_width // 32) for c in CHANNELS[:-1]) + (CHANNELS[-1],)
    if constant_lr:
        overrides["lr_decay_steps"] = None
    overrides["shards"] = tuple(kw["shards"])
    overrides["val_shards"] = tuple(kw["val_shards"] or ())
    last = train(TrainConfig.from_preset(preset, **overrides))
    click.echo(f"checkpoint: {last}")


@click.command(context_settings=CTX)
@click.version_option(p2data.__version__, prog_name="p2net-eval")
@click.option("--shards", cls=MultiValueOption, required=True,
              help="Evaluation shards (several after one --shards, or repeated); with "
                   "--localize: the query shards (test split).")
@click.option("--checkpoint", type=click.Path(path_type=Path, exists=True, dir_okay=False),
              default=None, help="A *.pt written by p2net-train.")
@click.option("--features", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Score any method's keypoints and descriptors from this HDF5 file "
                   "(layout: docs/format.md, 'Features files').")
@click.option("--export-features", type=click.Path(path_type=Path, dir_okay=False),
              default=None, help="Write the trained model's features to this file.")
@click.option("--keypoints", type=int, default=None,
              help="K per image/fragment [config: 10000].")
@click.option("--out", type=click.Path(path_type=Path), default=None, help="JSON results.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None)
@click.option("--compare-untrained", is_flag=True,
              help="Also evaluate the same network with its initial weights.")
@click.option("--max-pairs", type=int, default=None, help="Evaluate at most N pairs.")
@click.option("--resize", type=float, default=None,
              help="Image scale [default: the one the checkpoint was trained at].")
@click.option("--workers", type=int, default=None, help="DataLoader processes [config: 0].")
@click.option("--precision", type=click.Choice(["fp32", "bf16"]), default=None,
              help="Network inference precision [config: fp32].")
@click.option("--localize", is_flag=True,
              help="Visual localisation: each image of --shards against the fragments of "
                   "--map-shards, PnP-RANSAC; median errors and 5 cm / 5 deg recall.")
@click.option("--map-shards", cls=MultiValueOption, default=None,
              help="With --localize: the map's shards (training split).")
@click.option("--map-fragments", type=int, default=None,
              help="With --localize and the oracle retrieval: candidate map fragments per "
                   "query [config: 3].")
@click.option("--retrieval", default=None, metavar="PAIRS.txt|oracle",
              help="With --localize (required there): the map candidates of each query: the "
                   "fragments holding its retrieved database images in an hloc pairs file "
                   "(`query database` image names per line, relative to the scene), or "
                   "`oracle`: those the ground-truth pose overlaps most (an upper bound of "
                   "retrieval).")
@click.option("--retrieval-top-k", type=int, default=None,
              help="With --retrieval PAIRS.txt: retrieved database images used per query "
                   "[config: 10].")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@verbosity_options
@fail_cleanly
def eval_main(verbose: int, quiet: int, as_json: bool, localize: bool, **kw) -> None:
    """Evaluate a P2-Net checkpoint or any method's features file: FMR, inlier ratio,
    repeatability, recall, RR, loc; or localise test images against training fragments."""
    setup_logging(verbose, quiet)
    kw = {k: v for k, v in kw.items() if v is not None and v != ()}  # defaults: configs
    kw["shards"] = tuple(kw["shards"])
    map_opts = {k: kw.pop(k) for k in ("map_shards", "map_fragments", "retrieval",
                                       "retrieval_top_k") if k in kw}
    if localize:
        from p2net.localize import LocalizeConfig
        from p2net.localize import localize as run
        from p2net.report import format_localization_table

        for k in ("max_pairs", "workers", "export_features"):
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
        raise click.UsageError("--map-shards, --map-fragments and --retrieval need "
                               "--localize")
    from p2net.evaluate import EvalConfig, evaluate
    from p2net.report import format_table

    res = evaluate(EvalConfig(**kw))
    click.echo(json.dumps({k: res[k] for k in ("summary", "training_overlap")}, indent=1)
               if as_json else format_table(res))
