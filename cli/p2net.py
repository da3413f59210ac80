"""`p2net-train` and `p2net-eval` (the trainer lands with issue 4)."""

from __future__ import annotations

import sys

import click

import p2data


@click.command(context_settings={"help_option_names": ["-h", "--help"],
                                 "ignore_unknown_options": True})
@click.version_option(p2data.__version__, prog_name="p2net-train")
@click.argument("args", nargs=-1, type=click.UNPROCESSED)
def train_main(args: tuple[str, ...]) -> None:
    """Train P2-Net from p2data shards (not built yet)."""
    click.echo("p2net-train: not built yet (see the trainer issue)", err=True)
    sys.exit(2)


@click.command(context_settings={"help_option_names": ["-h", "--help"],
                                 "ignore_unknown_options": True})
@click.version_option(p2data.__version__, prog_name="p2net-eval")
@click.argument("args", nargs=-1, type=click.UNPROCESSED)
def eval_main(args: tuple[str, ...]) -> None:
    """Evaluate a P2-Net checkpoint on p2data shards (not built yet)."""
    click.echo("p2net-eval: not built yet (see the trainer issue)", err=True)
    sys.exit(2)
