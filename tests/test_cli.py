"""Every command has --help; --version works; the trainer placeholders exit 2."""

from __future__ import annotations

import json
import re

import h5py
import pytest
from click.testing import CliRunner

import p2data
from p2data_cli.main import main
from p2data_cli.p2net import eval_main, train_main


def test_version():
    r = CliRunner().invoke(main, ["--version"])
    assert r.exit_code == 0 and p2data.__version__ in r.output


@pytest.mark.parametrize("cmd", [[], ["synth"], ["check-dataset"], ["build-pairs"],
                                 ["inspect"]])
def test_help(cmd):
    r = CliRunner().invoke(main, [*cmd, "--help"])
    assert r.exit_code == 0 and "Usage" in r.output


@pytest.mark.parametrize("entry", [train_main, eval_main])
def test_trainer_commands_help_version_and_usage(entry):
    r = CliRunner().invoke(entry, ["--help"])
    assert r.exit_code == 0 and "--shards" in r.output
    assert p2data.__version__ in CliRunner().invoke(entry, ["--version"]).output
    r = CliRunner().invoke(entry, [])
    assert r.exit_code == 2 and "Missing option" in r.output


def test_synth_cli_writes_a_scene_and_rejects_bad_config(tmp_path):
    r = CliRunner().invoke(main, ["-q", "synth", "--out", str(tmp_path), "--scene", "tiny",
                                  "--num-sequences", "1", "--frames-per-sequence", "2"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "tiny/seq-01/frame-000001.depth.png").exists()
    r = CliRunner().invoke(main, ["synth", "--out", str(tmp_path), "--frames-per-sequence", "0"])
    assert r.exit_code == 2 and "frames_per_sequence must be >= 1" in r.output


def test_build_pairs_flags_override_the_preset(monkeypatch, tmp_path):
    import p2data.stages.pairs as bp

    seen = {}

    def fake(cfg):
        seen["cfg"] = cfg
        return [tmp_path / "manifest.json"]

    monkeypatch.setattr(bp, "build_pairs", fake)
    monkeypatch.setenv("P2DATA_7SCENES_ROOT", str(tmp_path))
    args = ["build-pairs", "--scene", "x", "--preset", "cross"]
    assert CliRunner().invoke(main, args).exit_code == 0
    c = seen["cfg"]
    assert (c.pairs, c.across_sequences, c.min_overlap, c.root) == ("cross", True, 0.3, tmp_path)
    assert CliRunner().invoke(main, [*args, "--within-sequence", "--min-overlap", "0.5",
                                     "--root", "/data"]).exit_code == 0
    c = seen["cfg"]
    assert (c.across_sequences, c.min_overlap, str(c.root)) == (False, 0.5, "/data")
    assert c.free_space_near_m == 0.8
    assert CliRunner().invoke(main, [*args, "--free-space-near", "0.4"]).exit_code == 0
    assert seen["cfg"].free_space_near_m == 0.4
    monkeypatch.delenv("P2DATA_7SCENES_ROOT")
    assert CliRunner().invoke(main, ["build-pairs", "--scene", "x"]).exit_code == 0
    assert str(seen["cfg"].root) == "data/7scenes"


def test_verbosity_after_the_subcommand(monkeypatch, tmp_path):
    """``p2data build-pairs ... -q`` is accepted and sets the same level as ``p2data -q``."""
    import logging

    import p2data.stages.pairs as bp

    monkeypatch.setattr(bp, "build_pairs", lambda cfg: [tmp_path / "manifest.json"])
    args = ["build-pairs", "--scene", "x", "--root", str(tmp_path)]
    for argv in (["-q", *args], [*args, "-q"], [*args, "--quiet"]):
        r = CliRunner().invoke(main, argv)
        assert r.exit_code == 0, r.output
        assert logging.getLogger().level == logging.WARNING, argv
    assert CliRunner().invoke(main, ["-q", *args, "-q"]).exit_code == 0
    assert logging.getLogger().level == logging.ERROR  # they add up
    assert CliRunner().invoke(main, [*args, "-v"]).exit_code == 0
    assert logging.getLogger().level == logging.DEBUG


def test_frames_per_fragment_alone_works_and_a_conflict_names_both_flags(synth_root, tmp_path):
    # --frames-per-fragment 3 alone: shards of the largest multiple of 3 up to 100 frames.
    out = tmp_path / "pairs"
    r = CliRunner().invoke(main, ["-q", "build-pairs", "--root", str(synth_root), "--scene",
                                  "synth", "--split", "all", "--frames-per-fragment", "3",
                                  "--out", str(out)])
    assert r.exit_code == 0, r.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["scenes"]["synth"]["all"]["config"]["frames_per_fragment"] == 3
    assert manifest["scenes"]["synth"]["all"]["config"]["frames_per_shard"] == 99
    with h5py.File(out / "synth" / "seq-01.h5") as f:
        first_last = f["fragments/source_frames"][()]
    assert sorted(first_last[:, 1] - first_last[:, 0] + 1) == [2, 3, 3]  # 8 frames
    r = CliRunner().invoke(main, ["build-pairs", "--root", str(synth_root), "--scene", "synth",
                                  "--frames-per-fragment", "3", "--frames-per-shard", "10",
                                  "--out", str(tmp_path / "bad")])
    assert r.exit_code != 0
    assert "--frames-per-shard 10" in r.output and "--frames-per-fragment 3" in r.output
    assert "--frames-per-shard 9" in r.output


def test_build_pairs_builds_every_scene_given(monkeypatch, tmp_path):
    import p2data.stages.pairs as bp

    calls = []
    monkeypatch.setattr(bp, "build_pairs",
                        lambda cfg: calls.append(cfg.scene) or [tmp_path / "manifest.json"])
    r = CliRunner().invoke(main, ["build-pairs", "--root", str(tmp_path), "--scene", "a",
                                  "--scene", "b"])
    assert r.exit_code == 0, r.output
    assert calls == ["a", "b"] and r.output.count(" shards in ") == 2


#: A help text ending with its default: "[default: X]", "[defaults: ...]" or the values the
#: presets give it, "[paper: X; cpu: Y]".
_SHOWS_DEFAULT = re.compile(r"\[(defaults?|[\w.+-]+): [^\[\]]*\]\.?\s*$")


def _flag_problems(commands: dict) -> tuple[list[str], list[str]]:
    """(flags without help, flags with a value whose help does not end with its default)."""
    import click as c

    missing, no_default = [], []
    for name, cmd in commands.items():
        for p in cmd.params:
            if not isinstance(p, c.Option) or p.name in ("help", "version"):
                continue
            if not (p.help or "").strip():
                missing.append(f"{name} {p.opts[0]}")
            takes_value = not p.is_flag and not p.count
            shown = p.show_default or _SHOWS_DEFAULT.search(p.help or "")
            if takes_value and not p.required and not shown:
                no_default.append(f"{name} {p.opts[0]}")
    return missing, no_default


def test_every_flag_says_what_it_does():
    """The one grammar's last rule: every flag of every command has help, and every flag
    with a value shows its default (the config's; a preset's for preset fields)."""
    from p2data_cli.p2net import eval_main as ev
    from p2data_cli.p2net import train_main as tr

    commands = {f"p2data {n}": cmd for n, cmd in main.commands.items()}
    commands |= {"p2net-train": tr, "p2net-eval": ev}
    missing, no_default = _flag_problems(commands)
    assert not missing, missing
    assert not no_default, no_default


def test_the_default_check_finds_a_flag_without_its_default():
    import click as c

    @c.command()
    @c.option("--good", default=3, show_default=True, help="Shown by click.")
    @c.option("--preset-values", default=None, help="Given by the presets [paper: 1; cpu: 2].")
    @c.option("--bare", default=None, help="Says nothing of its default.")
    @c.option("--brackets", default=None, help="Mentions [brackets] but no default.")
    def cmd(**kw):
        pass

    assert _flag_problems({"x": cmd}) == ([], ["x --bare", "x --brackets"])


def test_train_preset_choices_are_the_presets():
    # The choice list is written out (it must show without torch); it may not drift from
    # the presets p2net-train knows.
    from p2net.train.config import TRAIN_PRESETS

    preset = next(p for p in train_main.params if p.name == "preset")
    assert sorted(preset.type.choices) == sorted(TRAIN_PRESETS)
    assert TRAIN_PRESETS["transfer"]["keep_every"] == 550
    # the transfer recipe keeps the decay it was measured with when cpu's changes
    assert TRAIN_PRESETS["transfer"]["lr_decay_steps"] == 2000
