"""`p2net-train` and `p2net-eval`: thin wrappers around p2net.train and p2net.evaluate."""

from __future__ import annotations

import json
from pathlib import Path

import click

import p2data
from cli.common import fail_cleanly, setup_logging, verbosity_options

CTX = {"help_option_names": ["-h", "--help"]}


@click.command(context_settings=CTX)
@click.version_option(p2data.__version__, prog_name="p2net-train")
@click.option("--shards", multiple=True, required=True,
              help="Training shards: .h5 files, folders, globs or a manifest.json (repeatable).")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), required=True,
              help="Run folder: checkpoints (*.pt), metrics.jsonl, config.json.")
@click.option("--val-shards", multiple=True, help="Validation shards (never the training ones).")
@click.option("--epochs", default=10, show_default=True)
@click.option("--steps", type=int, default=None, help="Stop after N optimiser steps.")
@click.option("--batch-size", default=1, show_default=True)
@click.option("--lr", default=1e-4, show_default=True)
@click.option("--lr-decay", default=0.95, show_default=True, help="Per-epoch factor.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto",
              show_default=True)
@click.option("--seed", default=0, show_default=True)
@click.option("--resume", is_flag=True, help="Continue from OUT/last.pt.")
@click.option("--overwrite", is_flag=True, help="Start again in a folder that holds a run.")
@click.option("--crop", "crop_px", type=int, default=None,
              help="Random square crops of SIZE px [default: full image].")
@click.option("--width", default=128, show_default=True,
              help="First feature width of the point branch (doubling per level).")
@click.option("--pixel-width", type=int, default=None,
              help="Scale the pixel branch: channels 32,32,64,64,128... times W/32 "
                   "(descriptor stays 128) [default: the paper's].")
@click.option("--correspondences", "num_correspondences", default=128, show_default=True)
@click.option("--point-features", type=click.Choice(["ones", "ones+rgb"]), default="ones",
              show_default=True, help="Point-branch input: the paper's constant, or with colour.")
@click.option("--workers", default=0, show_default=True, help="DataLoader processes.")
@click.option("--det-weight", default=1.0, show_default=True,
              help="lambda of the detector loss; 0 = descriptor-only.")
@click.option("--det-negatives", type=click.Choice(["sampled", "full"]), default="sampled",
              show_default=True)
@verbosity_options
@fail_cleanly
def train_main(verbose: int, quiet: int, pixel_width: int | None, **kw) -> None:
    """Train P2-Net from p2data shards."""
    setup_logging(verbose, quiet)
    from p2net.model.pixel import CHANNELS
    from p2net.train import TrainConfig, train

    if pixel_width is not None:
        kw["pixel_channels"] = tuple(max(1, c * pixel_width // 32) for c in CHANNELS[:-1]) + (
            CHANNELS[-1],)
    kw["shards"], kw["val_shards"] = tuple(kw["shards"]), tuple(kw["val_shards"])
    last = train(TrainConfig(**kw))
    click.echo(f"checkpoint: {last}")


@click.command(context_settings=CTX)
@click.version_option(p2data.__version__, prog_name="p2net-eval")
@click.option("--shards", multiple=True, required=True, help="Evaluation shards (repeatable).")
@click.option("--checkpoint", type=click.Path(path_type=Path, exists=True, dir_okay=False),
              required=True, help="A *.pt written by p2net-train.")
@click.option("--keypoints", default=10000, show_default=True, help="K per image/fragment.")
@click.option("--out", type=click.Path(path_type=Path), default=None, help="JSON results.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto",
              show_default=True)
@click.option("--compare-untrained", is_flag=True,
              help="Also evaluate the same network with its initial weights.")
@click.option("--max-pairs", type=int, default=None, help="Evaluate at most N pairs.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@verbosity_options
@fail_cleanly
def eval_main(verbose: int, quiet: int, as_json: bool, **kw) -> None:
    """Evaluate a P2-Net checkpoint: FMR, inlier ratio, repeatability, recall, RR, loc."""
    setup_logging(verbose, quiet)
    from p2net.evaluate import EvalConfig, evaluate, format_table

    kw["shards"] = tuple(kw["shards"])
    res = evaluate(EvalConfig(**kw))
    click.echo(json.dumps(res["summary"], indent=1) if as_json else format_table(res))
