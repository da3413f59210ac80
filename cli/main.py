"""The `p2data` command."""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from pathlib import Path

import click

import p2data
from p2data.config import (
    BUILD_PAIRS_PRESETS,
    DATASETS,
    DEPTH_NOISE_MODELS,
    EXPORT_FORMATS,
    SYNTH_LAYOUTS,
    BuildPairsConfig,
    CheckDatasetConfig,
    DownloadConfig,
    ExportConfig,
    SynthConfig,
)
from p2data_cli.common import (
    ListCommand,
    config_options,
    fail_cleanly,
    given,
    list_option,
    setup_logging,
    subcommand_verbosity,
    verbosity_options,
)

ROOT_ENV = "P2DATA_7SCENES_ROOT"
DEFAULT_ROOT = Path("data/7scenes")


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(p2data.__version__, prog_name="p2data")
@verbosity_options
def main(verbose: int, quiet: int) -> None:
    """Calibrated 2D-3D (pixel-to-point) training data from RGB-D sequences."""
    setup_logging(verbose, quiet)


@main.command()
@click.option("--out", "out_dir", type=click.Path(path_type=Path), required=True,
              help="Dataset root to write into (a folder); a scene goes to OUT/SCENE.")
@click.option("--scene", default=SynthConfig.scene, show_default=True,
              help="Scene (folder) name; with --num-scenes N > 1, the prefix of SCENE-SEED.")
@click.option("--num-scenes", default=SynthConfig.num_scenes, show_default=True,
              help="Scenes to write: N > 1 writes SCENE-SEED for the seeds SEED ... SEED+N-1.")
@click.option("--num-sequences", default=SynthConfig.num_sequences,
              show_default=True, help="Sequences (trajectories) per scene.")
@click.option("--frames-per-sequence", default=SynthConfig.frames_per_sequence,
              show_default=True, help="Frames of each sequence.")
@click.option("--num-test-sequences", type=int, default=None,
              help="Sequences held out in the test split [default: 1 if several, else 0].")
@click.option("--seed", default=SynthConfig.seed, show_default=True,
              help="Seed of everything generated (of the first scene).")
@click.option("--depth-noise", "depth_noise_sigma_m", default=SynthConfig.depth_noise_sigma_m,
              show_default=True,
              help="Depth noise sigma in metres (at 1 m for the quadratic model).")
@click.option("--depth-noise-model", type=click.Choice(DEPTH_NOISE_MODELS),
              default=SynthConfig.depth_noise_model, show_default=True,
              help="quadratic: sigma grows with z^2 (a Kinect); constant: the same at any z.")
@click.option("--num-clutter", "n_clutter", default=SynthConfig.n_clutter, show_default=True,
              help="Small objects on the floor and reliefs on the walls.")
@click.option("--num-objects", "n_objects", default=SynthConfig.n_objects, show_default=True,
              help="Objects in the middle of the room.")
@click.option("--step", "step_m", default=SynthConfig.step_m, show_default=True,
              help="Camera travel per frame, metres (drawn with --variety).")
@click.option("--layout", type=click.Choice(SYNTH_LAYOUTS), default=SynthConfig.layout,
              show_default=True, help="Source layout to write (12scenes: one room; scannet, "
              "scannet-sens: one scan SCENE_NN per sequence; rgbdscenes: imgs/scene_NN/ and "
              "pc/NN.pose; folder: sequence folders described by scene.toml).")
@click.option("--variety", is_flag=True,
              help="Draw every choice of each scene from its seed: room shape and size, "
                   "furniture, clutter, textures, lights, exposure, a Kinect-v1-like sensor "
                   "(own cameras with --layout folder); recorded in synth.json. The room's "
                   "counts, depth noise and camera speed are then drawn too.")
@click.option("--exact-depth", is_flag=True,
              help="With --variety: no depth noise or quantisation (labels then meet the "
                   "checks against the true mesh).")
@click.option("--photo-textures", is_flag=True,
              help="With --variety: half of the materials are photographs that scikit-image "
                   "ships (CC0 / public domain, licences recorded in synth.json; pip install "
                   "'p2data[photos]').")
@click.option("--workers", default=SynthConfig.workers, show_default=True,
              help="Scenes written at once (processes); the output does not depend on it.")
@click.option("--overwrite", is_flag=True, help="Replace an existing scene.")
@subcommand_verbosity
@fail_cleanly
def synth(**kwargs) -> None:
    """Write synthetic scenes in the exact layout of a source (plus their true meshes)."""
    from p2data.synth import synth_scene

    ctx = click.get_current_context()
    if kwargs["variety"]:
        given = [p.opts[0] for p in ctx.command.params if p.name in DRAWN_BY_VARIETY and
                 ctx.get_parameter_source(p.name) == click.core.ParameterSource.COMMANDLINE]
        if given:
            raise click.UsageError(f"{', '.join(given)}: drawn for every scene with "
                                   "--variety (recorded in synth.json); leave them out")

    cfg = SynthConfig(**kwargs)
    files = synth_scene(cfg)
    folders = sorted({p.relative_to(cfg.out_dir).parts[0] for p in files})
    shown = folders if len(folders) <= 4 else [*folders[:2], "...", folders[-1]]
    click.echo(f"{', '.join(str(Path(cfg.out_dir) / n) for n in shown)}: {len(files)} files "
               f"({len(folders)} scene folders, {cfg.num_sequences} sequences x "
               f"{cfg.frames_per_sequence} frames each, {cfg.layout} layout)")


#: synth flags whose values --variety draws per scene (p2data.synth.variety).
DRAWN_BY_VARIETY = ("n_objects", "n_clutter", "depth_noise_sigma_m", "depth_noise_model",
                    "step_m")


def _dataset_option(f):
    return click.option("--dataset", type=click.Choice(DATASETS),
                        default=BuildPairsConfig.dataset, show_default=True,
                        help="The source's layout (docs/sources.md).")(f)


def _root_option(f):
    return click.option("--root", type=click.Path(path_type=Path), default=None,
                        help=f"Folder holding the scenes (7-Scenes: <scene>/ folders or "
                             f"<scene>.zip) [default: ${ROOT_ENV}, else ./data/7scenes, "
                             f"for 7scenes; the other sources need it].")(f)


def _scenes_option(what: str):
    return list_option("--scene", "scenes",
                       help=f"Scenes to {what}, repeated or comma-separated [default: every "
                            f"scene under the root].")


@main.command("check-dataset")
@_root_option
@_dataset_option
@_scenes_option("check")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@subcommand_verbosity
@fail_cleanly
def check_dataset(root: Path | None, dataset: str, scenes: tuple[str, ...],
                  as_json: bool) -> None:
    """Report frames found vs expected, broken files, bad poses and invalid depth.

    Exit status: 0 when everything is in order, 1 when problems were found.
    """
    from p2data.stages.check_dataset import check_dataset as run
    from p2data.stages.check_dataset import format_report

    report = run(CheckDatasetConfig(root=resolve_root(root, dataset), scenes=scenes,
                                    dataset=dataset))
    click.echo(json.dumps(report.to_dict(), indent=1) if as_json else format_report(report))
    sys.exit(0 if report.ok else 1)


def resolve_root(root: Path | None, dataset: str = "7scenes") -> Path:
    """--root, else (7-Scenes only) $P2DATA_7SCENES_ROOT, else ./data/7scenes."""
    if root is not None:
        return root
    if dataset != "7scenes":
        raise click.UsageError(f"--dataset {dataset} needs --root (the folder holding its "
                               "scenes)")
    env = os.environ.get(ROOT_ENV)
    return Path(env) if env else DEFAULT_ROOT


def all_scenes(root: Path, dataset: str) -> tuple[str, ...]:
    """Every scene of ``dataset`` under ``root`` (what --scene means when omitted)."""
    from p2data.datasets.registry import find_scenes
    from p2data.errors import InputError

    names = tuple(find_scenes(dataset, root))
    if not names:
        raise InputError(f"{root}: holds no {dataset} scene; point --root at the folder that "
                         "holds the scenes, or name them with --scene (docs/sources.md)")
    return names


def default_pairs_out(preset: str) -> Path:
    """build-pairs' --out when none is given: one folder per preset, so that builds of two
    presets never meet in one output."""
    return Path("out/pairs" if preset == "p2net" else f"out/pairs-{preset}")


def _preset_default(key: str, field) -> str:
    """``[p2net: 5; tsdf: 50]``: a build-pairs field's value in every preset (the config's
    default where a preset does not set it), for the help of its flag."""
    if field.metadata.get("cli") in ("flag", "list") or field.default is dataclasses.MISSING:
        return ""
    base = field.default
    values = {p: v.get(key, base) for p, v in BUILD_PAIRS_PRESETS.items()}
    if len(set(map(str, values.values()))) == 1:
        return f"[default: {base}]"
    return "[" + "; ".join(f"{p}: {v}" for p, v in values.items()) + "]"


@main.command("build-pairs")
@list_option("--scene", "scenes",
             help="Scenes (a 7-Scenes scene or any folder in its layout, e.g. from `p2data "
                  "synth`), repeated or comma-separated, built one after the other "
                  "[default: every scene under the root].")
@_root_option
@_dataset_option
@config_options(BuildPairsConfig, _preset_default, skip=("root", "scene", "dataset"))
@subcommand_verbosity
@fail_cleanly
def build_pairs(root: Path | None, dataset: str, scenes: tuple[str, ...], **kw) -> None:
    """Fragments, image-fragment pairs and calibrated occlusion-aware labels, as HDF5 shards."""
    from p2data.stages.pairs import build_pairs as run

    flags = given(kw, BuildPairsConfig)
    preset = flags.pop("preset", BuildPairsConfig.preset)
    if flags.get("out_dir") is None:
        flags["out_dir"] = default_pairs_out(preset)
    root = resolve_root(root, dataset)
    scenes = scenes or all_scenes(root, dataset)
    cfgs = [BuildPairsConfig.from_preset(preset, root=root, dataset=dataset, scene=scene,
                                         **flags)
            for scene in scenes]  # every config checked before the first build
    for cfg in cfgs:
        paths = run(cfg)
        click.echo(f"{len(paths) - 1} shards in {Path(cfg.out_dir) / cfg.scene}, manifest "
                   f"{paths[-1]}")
        if Path(paths[-1]).is_file():
            click.echo(pair_counts(paths[-1], cfg.scene, cfg.split))


def pair_counts(manifest: Path, scene: str, split: str | None = None) -> str:
    """``scene: N pairs (split S; seq-01 a, seq-02 b)`` from the build's manifest entry
    (every split's when ``split`` is None)."""
    doc = json.loads(Path(manifest).read_text())
    parts = []
    for name, entry in sorted(doc["scenes"].get(scene, {}).items()):
        if split is not None and name != split:
            continue
        totals = entry.get("totals", {})
        seqs = ", ".join(f"{k} {v}" for k, v in totals.get("pairs_by_sequence", {}).items())
        parts.append(f"{scene}: {totals.get('pairs', 0)} pairs (split {name}; {seqs})")
    return "\n".join(parts)


@main.command()
@click.argument("shard", type=click.Path(path_type=Path, exists=True, dir_okay=False))
@click.option("--verify", "do_verify", is_flag=True,
              help="Check schema, dtypes, bounds, offsets, poses and checksums; on problems "
              "list them and exit 2.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@click.option("--render", "render_pair", type=int, default=None, metavar="PAIR",
              help="Draw pair PAIR (its index in the shard) to --png [default: none].")
@click.option("--png", "out_png", type=click.Path(path_type=Path), default=None,
              help="The PNG file --render writes [default: none; required with --render].")
@click.option("--color-by", type=click.Choice(["depth", "residual"]), default="depth",
              show_default=True, help="What the labelled pixels' colour shows in --render.")
@subcommand_verbosity
@fail_cleanly
def inspect(shard: Path, do_verify: bool, as_json: bool, render_pair: int | None,
            out_png: Path | None, color_by: str) -> None:
    """Summarise a shard; optionally verify it and draw one pair."""
    from p2data import schema
    from p2data.errors import InputError
    from p2data.stages import inspect as ins

    if render_pair is not None and out_png is None:
        raise click.UsageError("--render needs --png FILE.png")
    problems = ins.verify(shard) if do_verify else None
    if problems:
        # A damaged shard has no trustworthy summary: its problems, then one error line.
        if as_json:
            click.echo(json.dumps({"path": str(shard), "problems": problems}, indent=1))
        else:
            click.echo("verify      PROBLEMS")
            for p in problems:
                click.echo(f"  ! {p}")
        raise InputError(f"{shard}: {len(problems)} problem(s) found by --verify (first: "
                         f"{problems[0]}); {schema.REBUILD}")
    summary = ins.summarize(shard)
    if as_json:
        click.echo(json.dumps({**summary, "problems": problems}, indent=1))
    else:
        click.echo(ins.format_summary(summary))
        if problems is not None:
            click.echo("verify      " + ("OK" if not problems else "PROBLEMS"))
            for p in problems:
                click.echo(f"  ! {p}")
    if render_pair is not None:
        click.echo(f"rendered    {ins.render_pair(shard, render_pair, out_png, color_by)}")


@main.command("download", cls=ListCommand)
@click.argument("source", required=False)
@list_option("--scene", "scenes", help="Archives to fetch: 7-Scenes scenes, TUM sequences, "
             "12-Scenes apartments (apt1 ...), repeated or comma-separated [default: all "
             "the source offers].")
@click.option("--root", type=click.Path(path_type=Path), default=Path("data"),
              show_default=True, help="Folder the source's folder goes under (7scenes: "
              "ROOT/7scenes/chess.zip, where build-pairs --scene chess reads by default).")
@click.option("--list", "list_only", is_flag=True,
              help="Print what each source offers, its size and licence, and exit.")
@click.option("--mirror", default=None, envvar="P2DATA_MIRROR",
              help="Base URL of a mirror holding each archive under its own file name at "
              "its root (`python -m http.server` in a folder of archives is one) "
              "[default: $P2DATA_MIRROR, else the registry's URLs].")
@click.option("--timeout", "timeout_s", type=float, default=60.0, show_default=True,
              help="Seconds without data before a try fails.")
@click.option("--retries", type=int, default=5, show_default=True,
              help="Tries after the first (each resumes where the last stopped).")
@click.option("--backoff", "backoff_s", type=float, default=1.0, show_default=True,
              help="Seconds before the first retry, doubled at each.")
@subcommand_verbosity
@fail_cleanly
def download(source: str | None, scenes: tuple[str, ...], root: Path, list_only: bool,
             mirror: str | None, timeout_s: float, retries: int, backoff_s: float) -> None:
    """Fetch a source's archives, resumable and verified, then check what arrived.

    Each archive is fetched into a hidden part file (resumed by a range request), its size
    and every member's CRC checked, its sha256 pinned in ROOT/downloads.lock on the first
    download and compared on every later one, then renamed; TUM, RGB-D Scenes v2 and
    12-Scenes are unpacked (7-Scenes stays zipped: build-pairs reads it in place).
    check-dataset's verdict on what was fetched is printed last.
    """
    from p2data.stages import download as dl
    from p2data.stages.check_dataset import check_dataset as check
    from p2data.stages.check_dataset import format_report

    if list_only:
        click.echo(dl.format_list())
        return
    if source is None:
        raise click.UsageError("name a SOURCE: 7scenes, tum, rgbdscenes, 12scenes, scannet "
                               "(p2data download --list)")
    cfg = DownloadConfig(source=source, root=root, scenes=scenes, mirror=mirror,
                         timeout_s=timeout_s, retries=retries, backoff_s=backoff_s)
    paths = dl.download(cfg)
    folder = root / dl.registry()[source]["folder"]
    click.echo(f"{len(paths)} archive(s) in {folder}, verified; sha256 in "
               f"{root / dl.LOCK}")
    report = check(CheckDatasetConfig(root=folder, dataset=source,
                                      scenes=dl.check_scenes(source, paths)))
    click.echo(format_report(report))


@main.command("export", cls=ListCommand)
@click.option("--to", "to", type=click.Choice(EXPORT_FORMATS), required=True,
              help="Target layout: 2d3dmatr (vision3d's SevenScenes2D3DHardPairDataset), "
                   "p2net (the official P2-Net code), kapture (docs/export.md).")
@list_option("--shards", required=True,
             help="Shards: .h5 files, folders, globs (quoted) or a build manifest.json.")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), required=True,
              help="Output folder: empty or new (a re-run resumes an interrupted export).")
@list_option("--scene", "scenes", help="Only the shards of these scenes, repeated or "
             "comma-separated [default: every scene of the shards].")
@click.option("--overwrite", is_flag=True, help="Replace an earlier export in --out.")
@list_option("--val-sequences",
             help="2d3dmatr: train sequences written as val: last (each scene's last, if it "
                  "has two or more), none, or names (seq-02 or chess/seq-02) "
                  f"[default: {ExportConfig.val_sequences}].")
@click.option("--intrinsics-mismatch", type=click.Choice(["error", "skip"]),
              default=ExportConfig.intrinsics_mismatch, show_default=True,
              help="2d3dmatr, p2net (one camera per scene): refuse a scene whose pairs "
                   "differ in K, or leave out the pairs that differ from its first.")
@subcommand_verbosity
@fail_cleanly
def export_cmd(shards: tuple[str, ...], val_sequences: tuple[str, ...],
               scenes: tuple[str, ...], **kwargs) -> None:
    """Write shards in the layout another project's own loader reads."""
    from p2data.stages.export import export

    if val_sequences:
        kwargs["val_sequences"] = ",".join(val_sequences)
    path = export(ExportConfig(shards=tuple(shards), scenes=tuple(scenes), **kwargs))
    doc = json.loads(path.read_text())
    counts = doc.get("counts", {})
    left = doc.get("left_out", {})
    click.echo(f"{doc['to']} export in {path.parent}: {counts.get('pairs', 0)} pairs, "
               f"{counts.get('images', 0)} images, {counts.get('fragments', 0)} fragments"
               f" ({doc.get('mode')}); left out: "
               + (", ".join(f"{v['count']} {k}" for k, v in left.items()) or "nothing")
               + f"; {path}")


@main.command("report")
@click.argument("build", type=click.Path(path_type=Path, exists=True))
@click.option("--out", "report_dir", type=click.Path(path_type=Path), default=None,
              help="Folder of the card (README.md and figures) [default: BUILD/report].")
@list_option("--scene", "scenes", help="Scenes of the build to describe, repeated or "
             "comma-separated [default: every scene of the build].")
@subcommand_verbosity
@fail_cleanly
def report_cmd(build: Path, report_dir: Path | None, scenes: tuple[str, ...]) -> None:
    """Write a dataset card of a build: per-sequence counts, distributions, label heat maps,
    rendered pairs, what was dropped, the config and the source's licence."""
    from p2data.stages.dataset_card import write_card

    click.echo(f"dataset card: {write_card(build, report_dir, scenes)}")


if __name__ == "__main__":
    main()
