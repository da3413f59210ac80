"""What a new user meets first: sequence names that select a sequence's parts, unquoted
shell globs, defaults that compose, one way to give roots and scenes, progress that obeys
-q, no flag that does nothing, every config field behind a flag, a clear line without
torch."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from p2data import schema
from p2data.config import BuildPairsConfig, CheckDatasetConfig, ExportConfig, SynthConfig
from p2data.stages.pairs import build_pairs
from p2data_cli import p2net as p2net_cli
from p2data_cli.main import main
from p2data_cli.p2net import DERIVED, TRAIN_FLAGS, eval_main, train_main

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def parts(synth_root, tmp_path_factory) -> Path:
    """synth_root built with 4 frames per shard: every 8-frame sequence in two parts."""
    out = tmp_path_factory.mktemp("parts")
    build_pairs(BuildPairsConfig.from_preset("cpu", root=synth_root, scene="synth", out_dir=out,
                                             split="all", frames_per_fragment=2,
                                             frames_per_shard=4))
    return out


def test_a_sequence_name_selects_its_parts(parts):
    names = sorted(p.name for p in (parts / "synth").glob("*.h5"))
    assert names == ["seq-01-part000.h5", "seq-01-part001.h5", "seq-02-part000.h5",
                     "seq-02-part001.h5"]
    got = schema.resolve_shards([parts / "synth/seq-01.h5"])
    assert [p.name for p in got] == names[:2]
    got = schema.resolve_shards([str(parts / "synth/seq-0[1-2].h5")])
    assert [p.name for p in got] == names
    # a part file is still itself; a sequence that is not there is still an error
    assert schema.resolve_shards([parts / "synth" / names[3]]) == [parts / "synth" / names[3]]
    with pytest.raises(FileNotFoundError, match="seq-07.h5: no shards there"):
        schema.resolve_shards([parts / "synth/seq-07.h5"])


@pytest.mark.slow
def test_unquoted_shell_globs_after_shards_train(parts, tmp_path):
    files = sorted(str(p) for p in (parts / "synth").glob("seq-01-*.h5"))
    val = sorted(str(p) for p in (parts / "synth").glob("seq-02-*.h5"))
    # what the shell passes for --shards out/synth/seq-01-*.h5 --val-shards ...seq-02-*.h5
    args = ["--preset", "cpu", "--shards", *files, "--val-shards", *val, "--out",
            str(tmp_path / "run"), "--steps", "1", "--allow-test-shards", "-q"]
    r = CliRunner().invoke(train_main, args)
    assert r.exit_code == 0, r.output
    cfg = json.loads((tmp_path / "run/config.json").read_text())
    assert cfg["shards"] == files and cfg["val_shards"] == val
    # a word that follows no list option is still an error
    r = CliRunner().invoke(train_main, ["stray", "--shards", files[0]])
    assert r.exit_code == 2


@pytest.mark.slow
def test_defaults_compose_build_pairs_then_p2net_train(synth_root, tmp_path, monkeypatch):
    """`p2data build-pairs --scene S` (1.5 cm shards into out/pairs) then `p2net-train
    --shards out/pairs`: a CPU recipe that fits the shards, said in the log."""
    (tmp_path / "data").mkdir()
    shutil.copytree(synth_root, tmp_path / "data/7scenes")
    env = {k: v for k, v in os.environ.items() if k != "P2DATA_7SCENES_ROOT"}
    env["CUDA_VISIBLE_DEVICES"] = ""
    r = subprocess.run([BIN / "p2data", "build-pairs", "--scene", "synth"], cwd=tmp_path,
                       env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out/pairs/synth/seq-01.h5").exists()
    r = subprocess.run([BIN / "p2net-train", "--shards", "out/pairs", "--steps", "1"],
                       cwd=tmp_path, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "no --preset: no GPU and" in r.stderr and "the cpu-half recipe" in r.stderr
    assert "no --out: the run goes to out/run-cpu-half" in r.stderr
    cfg = json.loads((tmp_path / "out/run-cpu-half/config.json").read_text())
    assert cfg["preset"] == "cpu-half" and cfg["model"]["first_voxel_m"] == 0.015
    # every build-pairs preset writes to its own default --out
    r = subprocess.run([BIN / "p2data", "build-pairs", "--scene", "synth", "--preset", "cpu",
                        "-q"], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out/pairs-cpu/synth/seq-01.h5").exists()
    from p2net.train.config import choose_preset

    assert choose_preset((str(tmp_path / "out/pairs-cpu"),), "cpu")[0] == "cpu"


def test_the_paper_recipe_on_a_cpu_says_how_long_it_takes(caplog, monkeypatch):
    import torch

    # the expected time scales by the threads torch uses: fix them at the 2 it was measured
    # on (the suite runs one thread a process, a developer's shell two or more)
    monkeypatch.setattr(torch, "get_num_threads", lambda: 2)
    from p2net.train.config import TrainConfig
    from p2net.train.trainer import say_expected_time

    caplog.set_level(logging.INFO, logger="p2net.train")
    cfg = TrainConfig.from_preset("paper", shards=("x",), out_dir=Path("."))
    say_expected_time(cfg, torch.device("cpu"), 20 * 26000)
    msg = caplog.records[-1]
    assert msg.levelno == logging.WARNING
    assert "520000 steps of the paper recipe on a CPU: about 24 s a step" in msg.getMessage()
    assert "days here" in msg.getMessage() and "--preset cpu" in msg.getMessage()
    # a short run says minutes, not "about 0.0 hours"
    caplog.set_level(logging.INFO, logger="p2net.train.trainer")
    cpu = TrainConfig.from_preset("cpu", shards=("x",), out_dir=Path("."))
    say_expected_time(cpu, torch.device("cpu"), 1000)
    short = caplog.records[-1].getMessage()
    assert short.endswith(" min here") and "0.0 hours" not in short


def test_durations_read_in_their_unit():
    from p2net.train.trainer import duration

    assert [duration(s) for s in (12, 300, 4 * 3600, 5 * 86400)] == \
        ["12 s", "5 min", "4.0 hours", "5.0 days"]


def test_folders_give_the_train_split_without_the_validation_shards(synth_pairs, tmp_path,
                                                                    caplog):
    """One --out holds train (seq-01) and test (seq-02) shards: a folder trains on the
    train split; a validation sequence given is left out of training."""
    from p2net.data.provenance import select_training_shards

    caplog.set_level(logging.INFO, logger="p2net.data.provenance")
    train, val = select_training_shards((str(synth_pairs),), (), False)
    assert [p.name for p in train] == ["seq-01.h5"]
    assert "1 test-split shards left out of training (seq-02.h5)" in caplog.text
    with pytest.raises(Exception, match="no training shards left"):
        select_training_shards((str(synth_pairs),), (str(synth_pairs / "synth/seq-01.h5"),),
                               False)
    # named explicitly, a test-split shard is refused by the split guard as before
    r = CliRunner().invoke(train_main, ["--preset", "cpu", "--first-voxel", "0.015",
                                        "--shards", str(synth_pairs / "synth/seq-02.h5"),
                                        "--out", str(tmp_path / "r"), "--steps", "1"])
    assert r.exit_code == 2 and "belong to the test split" in r.output


def test_one_way_to_give_roots_and_scenes(synth_root, tmp_path, monkeypatch):
    monkeypatch.setenv("P2DATA_7SCENES_ROOT", str(synth_root))
    r = CliRunner().invoke(main, ["-q", "check-dataset", "--json"])  # the root: the variable
    assert r.exit_code == 0, r.output
    assert [s["scene"] for s in json.loads(r.stdout)["scenes"]] == ["synth"]
    out = tmp_path / "pairs"
    r = CliRunner().invoke(main, ["-q", "build-pairs", "--out", str(out), "--split", "all"])
    assert r.exit_code == 0, r.output  # no --scene: every scene under the root
    assert sorted(p.name for p in (out / "synth").glob("*.h5")) == ["seq-01.h5", "seq-02.h5"]
    r = CliRunner().invoke(main, ["report", str(out), "--scene", "nothere"])
    assert r.exit_code == 2 and "holds no scene nothere" in r.output
    r = CliRunner().invoke(main, ["export", "--to", "p2net", "--shards", str(out), "--scene",
                                  "other", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "no shard of the scenes other" in r.output
    monkeypatch.delenv("P2DATA_7SCENES_ROOT")
    monkeypatch.chdir(tmp_path)  # ./data/7scenes: not there
    r = CliRunner().invoke(main, ["check-dataset"])
    assert r.exit_code == 2 and "data/7scenes" in r.output


@pytest.mark.slow
@pytest.mark.parametrize("quiet", [False, True])
def test_progress_without_a_terminal_and_silent_with_q(synth_root, synth_pairs, tmp_path,
                                                       quiet):
    q = ["-q"] if quiet else []
    runs = {
        "synth": [BIN / "p2data", *q, "synth", "--out", str(tmp_path / "s"), "--scene",
                  "room", "--num-scenes", "2", "--num-sequences", "1",
                  "--frames-per-sequence", "2", "--workers", "2"],
        "check": [BIN / "p2data", *q, "check-dataset", "--root", str(synth_root)],
        "build": [BIN / "p2data", *q, "build-pairs", "--root", str(synth_root), "--scene",
                  "synth", "--split", "all", "--out", str(tmp_path / "p"), "--preset", "cpu"],
        "train": [BIN / "p2net-train", *q, "--preset", "cpu", "--shards",
                  str(tmp_path / "p/synth/seq-01.h5"), "--out", str(tmp_path / "r"),
                  "--steps", "2"],
        "eval": [BIN / "p2net-eval", *q, "--shards", str(tmp_path / "p/synth/seq-01.h5"),
                 "--checkpoint", str(tmp_path / "r/last.pt"), "--max-pairs", "1"],
        "export": [BIN / "p2data", *q, "export", "--to", "p2net", "--shards",
                   str(tmp_path / "p"), "--out", str(tmp_path / "e")],
    }
    for name, cmd in runs.items():
        r = subprocess.run(cmd, capture_output=True, text=True, stdin=subprocess.DEVNULL)
        assert r.returncode in (0, 1), (name, r.stderr[-2000:])  # check-dataset: 1 = found
        lines = [line for line in r.stderr.splitlines() if "p2data.progress" in line]
        if quiet:
            assert not lines, (name, lines)
        else:
            assert lines and " left" in lines[-1], (name, r.stderr[-2000:])


def test_flags_that_did_nothing_are_gone_or_errors(tmp_path):
    r = CliRunner().invoke(main, ["build-pairs", "--scene", "x", "--seed", "1"])
    assert r.exit_code == 2 and "No such option '--seed'" in r.output
    r = CliRunner().invoke(main, ["synth", "--out", str(tmp_path), "--variety",
                                  "--num-objects", "3"])
    assert r.exit_code == 2 and "--num-objects: drawn for every scene with --variety" in \
        r.output
    assert "seed" not in {f.name for f in dataclasses.fields(BuildPairsConfig)}


def test_without_torch_the_trainer_says_what_to_install_and_exits_2(monkeypatch):
    monkeypatch.setattr(p2net_cli, "_NO_TORCH", True)
    for entry in (train_main, eval_main):
        r = CliRunner().invoke(entry, ["--shards", "x"])
        assert r.exit_code == 2
        assert "pip install torch==2.13.0 'p2data[train]'" in r.output


def test_help_lists_every_field_of_every_config():
    """Every field of every command's config has a flag (or is named as derived from one)."""
    from p2net.data.dataset import DataConfig
    from p2net.eval.evaluate import EvalConfig
    from p2net.eval.localize import LocalizeConfig
    from p2net.eval.metrics import Thresholds
    from p2net.model.p2net import ModelConfig
    from p2net.train.config import TrainConfig
    from p2net.train.losses import LossConfig

    def dests(cmd) -> set[str]:
        return {p.name for p in cmd.params}

    train = {TRAIN_FLAGS.get(d, d) for d in dests(train_main)} | set(DERIVED)
    want = [f.name for f in dataclasses.fields(TrainConfig)
            if f.name not in ("model", "data", "loss")]
    want += [f"{g}.{f.name}" for g, c in (("model", ModelConfig), ("data", DataConfig),
                                          ("loss", LossConfig))
             for f in dataclasses.fields(c)]
    assert not [w for w in want if w not in train], [w for w in want if w not in train]
    ev = dests(eval_main) | {"queries"}  # --shards with --localize
    for cls in (EvalConfig, LocalizeConfig):
        missing = [f.name for f in dataclasses.fields(cls) if f.name not in ev]
        assert not missing, (cls.__name__, missing)
    thresholds = next(p for p in eval_main.params if p.name == "thresholds")
    assert all(f.name in thresholds.help for f in dataclasses.fields(Thresholds))
    for name, cls, renamed in (("build-pairs", BuildPairsConfig, {"scene": "scenes"}),
                               ("synth", SynthConfig, {}),
                               ("export", ExportConfig, {}),
                               ("check-dataset", CheckDatasetConfig, {})):
        have = dests(main.commands[name])
        missing = [f.name for f in dataclasses.fields(cls)
                   if renamed.get(f.name, f.name) not in have]
        assert not missing, (name, missing)
