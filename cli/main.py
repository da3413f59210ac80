"""The `p2data` command."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

import p2data
from cli.common import fail_cleanly, setup_logging, verbosity_options
from p2data.config import CheckDatasetConfig, SynthConfig


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(p2data.__version__, prog_name="p2data")
@verbosity_options
def main(verbose: int, quiet: int) -> None:
    """Calibrated 2D-3D (pixel-to-point) training data from RGB-D sequences."""
    setup_logging(verbose, quiet)


@main.command()
@click.option("--out", "out_dir", type=click.Path(path_type=Path), required=True,
              help="Dataset root to write into; the scene goes to OUT/SCENE.")
@click.option("--scene", default="synth", show_default=True, help="Scene (folder) name.")
@click.option("--sequences", default=2, show_default=True, help="Number of sequences.")
@click.option("--frames", default=60, show_default=True, help="Frames per sequence.")
@click.option("--seed", default=0, show_default=True, help="Seed of everything generated.")
@click.option("--test-sequences", type=int, default=None,
              help="Sequences held out in TestSplit.txt [default: 1 if several].")
@click.option("--depth-noise", "depth_noise_sigma_m", default=0.0, show_default=True,
              help="Depth noise sigma in metres at 1 m (grows with z^2).")
@click.option("--objects", "n_objects", default=10, show_default=True,
              help="Objects in the middle of the room.")
@click.option("--overwrite", is_flag=True, help="Replace an existing scene.")
@fail_cleanly
def synth(**kwargs) -> None:
    """Write a synthetic scene in the exact 7-Scenes layout (plus its true mesh)."""
    from p2data.stages.synth import synth_scene

    cfg = SynthConfig(**kwargs)
    files = synth_scene(cfg)
    click.echo(f"{Path(cfg.out_dir) / cfg.scene}: {len(files)} files "
               f"({cfg.sequences} sequences x {cfg.frames} frames)")


@main.command("check-dataset")
@click.option("--root", type=click.Path(path_type=Path), required=True,
              help="Folder holding <scene>/ folders or <scene>.zip downloads.")
@click.option("--scene", "scenes", multiple=True,
              help="Scene to check (repeatable) [default: all].")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@fail_cleanly
def check_dataset(root: Path, scenes: tuple[str, ...], as_json: bool) -> None:
    """Report frames found vs expected, broken files, bad poses and invalid depth.

    Exit status: 0 when everything is in order, 1 when problems were found.
    """
    from p2data.stages.check_dataset import check_dataset as run
    from p2data.stages.check_dataset import format_report

    report = run(CheckDatasetConfig(root=root, scenes=scenes))
    click.echo(json.dumps(report.to_dict(), indent=1) if as_json else format_report(report))
    sys.exit(0 if report.ok else 1)


if __name__ == "__main__":
    main()
