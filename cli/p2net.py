"""`p2net-train` and `p2net-eval`: thin wrappers around p2net.train, p2net.eval.evaluate and
p2net.eval.localize (cli/p2net_train.py is the torchrun entry of p2net-train). Their options
are made from the configs' fields (p2net.train.config, p2net.eval.config: each knob is one
field with its help), so a new field is a new flag; the configs import without torch, so
--help shows every option and default with p2data alone."""

from __future__ import annotations

import dataclasses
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
    config_fields,
    config_options,
    derived_fields,
    fail_cleanly,
    given,
    setup_logging,
    verbosity_options,
)
from p2net.eval.config import EvalConfig, LocalizeConfig
from p2net.train.config import TRAIN_PRESETS, TrainConfig

_NO_TORCH = importlib.util.find_spec("torch") is None

TORCH_MISSING = ("p2net-train and p2net-eval need PyTorch, an optional extra of p2data: "
                 "pip install torch==2.13.0 'p2data[train]' (torch first: the CPU build; a "
                 "plain torch requirement may pull a multi-GB CUDA build)")

CTX = {"help_option_names": ["-h", "--help"]}
log = logging.getLogger(__name__)

#: p2net-train's flags (click parameter name -> TrainConfig key, ``model.x`` for the
#: composed configs), and the fields without a flag of their own (key -> where their value
#: comes from); both made from the configs' fields.
TRAIN_FLAGS = {k.replace(".", "__"): k for k, _, _ in config_fields(TrainConfig)}
DERIVED = derived_fields(TrainConfig)


def _need_torch() -> None:
    """Without PyTorch: one line with the install command, exit 2 (bad set-up, as bad
    input)."""
    if _NO_TORCH:
        click.echo(f"error: {TORCH_MISSING}", err=True)
        sys.exit(EXIT_BAD_INPUT)


def _train_default(key: str, field: dataclasses.Field) -> str:
    """``[paper: 0.0001; cpu: 0.001; ...]``: a TrainConfig field's value in each preset
    (``model.x`` for the composed configs), for the help of its flag."""
    if field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
        return ""
    if field.metadata.get("cli") in ("flag", "list") and not field.default:
        return ""
    values = {}
    for name in TRAIN_PRESETS:
        v = TrainConfig.from_preset(name, shards=("x",), out_dir=Path("."))
        for part in key.split("."):
            v = getattr(v, part)
        values[name] = ",".join(map(str, v)) if isinstance(v, tuple) else v
    if len(set(map(str, values.values()))) == 1:
        return f"[default: {next(iter(values.values()))}]"
    return "[" + "; ".join(f"{k}: {v}" for k, v in values.items()) + "]"


def _eval_default(key: str, field: dataclasses.Field) -> str:
    if field.metadata.get("cli") in ("flag", "list", "assign") or \
            field.default is dataclasses.MISSING:
        return ""
    return f"[default: {field.default}]"


@click.command(cls=ListCommand, context_settings=CTX)
@click.version_option(p2data.__version__, prog_name="p2net-train")
@config_options(TrainConfig, _train_default, required=("shards",))
@click.option("--constant-lr", is_flag=True,
              help="No learning-rate decay (a shorthand for no --lr-decay-steps).")
@click.option("--pixel-width", type=int, default=None,
              help="Scale the pixel branch: channels 32,32,64,64,128... times W/32 (the "
                   "descriptor stays 128; a shorthand for --pixel-channels) [default: the "
                   "preset's channels].")
@verbosity_options
@fail_cleanly
def train_main(verbose: int, quiet: int, pixel_width: int | None, constant_lr: bool,
               **kw) -> None:
    """Train P2-Net from p2data shards."""
    _need_torch()
    setup_logging(verbose, quiet)
    from p2net.model.pixel import scaled_channels
    from p2net.train import train
    from p2net.train.config import choose_preset

    overrides = given(kw, TrainConfig)
    preset = overrides.pop("preset", None)
    if pixel_width is not None:
        overrides["model.pixel_channels"] = scaled_channels(pixel_width)
    if constant_lr:
        overrides["lr_decay_steps"] = None
    overrides.setdefault("val_shards", ())
    if preset is None:
        preset, why = choose_preset(overrides["shards"], overrides.get("device", "auto"))
        log.info("no --preset: %s", why)
    if overrides.get("out_dir") is None:
        overrides["out_dir"] = Path(f"out/run-{preset}")
        log.info("no --out: the run goes to %s", overrides["out_dir"])
    last = train(TrainConfig.from_preset(preset, **overrides))
    click.echo(f"checkpoint: {last}")


#: LocalizeConfig's fields that EvalConfig's flags already give (the same names), and its
#: queries (--shards with --localize).
_SHARED = tuple(f.name for f in dataclasses.fields(LocalizeConfig)
                if f.name in EvalConfig.__dataclass_fields__) + ("queries",)


@click.command(cls=ListCommand, context_settings=CTX)
@click.version_option(p2data.__version__, prog_name="p2net-eval")
@config_options(EvalConfig, _eval_default, required=("shards",))
@click.option("--localize", is_flag=True,
              help="Visual localisation: each image of --shards against the fragments of "
                   "--map-shards, PnP-RANSAC; median errors and 5 cm / 5 deg recall.")
@config_options(LocalizeConfig, _eval_default, skip=_SHARED)
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@verbosity_options
@fail_cleanly
def eval_main(verbose: int, quiet: int, as_json: bool, localize: bool, **kw) -> None:
    """Evaluate a P2-Net checkpoint or any method's features file: FMR, inlier ratio,
    repeatability, recall, RR, loc; or localise test images against training fragments."""
    _need_torch()
    setup_logging(verbose, quiet)
    from p2net.eval.config import Thresholds

    ev, loc = given(kw, EvalConfig), given(kw, LocalizeConfig)
    if "thresholds" in ev or "protocol" in ev:
        # the protocol's threshold set, then each --threshold
        ev["thresholds"] = loc["thresholds"] = Thresholds.of(
            ev.get("protocol", "p2net"), **dict(ev.get("thresholds", ())))
    map_only = {k: v for k, v in loc.items() if k not in ev}
    if localize:
        from p2net.eval.localize import localize as run
        from p2net.eval.tables import format_localization_table

        extra = sorted(set(ev) - set(LocalizeConfig.__dataclass_fields__) - {"shards"})
        if extra:
            raise click.UsageError(f"--{extra[0].replace('_', '-')} does not apply to "
                                   f"--localize")
        res = run(LocalizeConfig(queries=tuple(ev["shards"]), **loc))
        click.echo(json.dumps({k: res[k] for k in ("summary", "training_overlap",
                                                    "retrieval", "retrieval_kind")}, indent=1)
                   if as_json else format_localization_table(res))
        return
    if map_only:
        raise click.UsageError("--map-shards, --map-fragments, --retrieval, "
                               "--retrieval-top-k and --max-queries need --localize")
    from p2net.eval.evaluate import evaluate
    from p2net.eval.tables import format_table

    res = evaluate(EvalConfig(**ev))
    click.echo(json.dumps({k: res[k] for k in ("summary", "training_overlap", "protocol",
                                                "published") if k in res}, indent=1)
               if as_json else format_table(res))
