"""Training that survives a kill: a run killed (SIGKILL, a real process kill) after a
mid-epoch checkpoint and resumed ends with the weights of an uninterrupted run, and its
metrics hold each step once; in one process and through a 2-process gloo run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from p2net.train import train
from p2net.train.checkpoints import load_checkpoint
from p2net.train.config import TrainConfig
from p2net.train.run_dir import read_metrics

# 8 training pairs (one epoch = 8 steps at batch 1, 4 global steps with 2 ranks); a
# checkpoint every 3 steps lands mid-epoch.
ARGS = ["--preset", "cpu", "--crop", "64", "--crop-points", "--width", "8", "--pixel-width",
        "8", "--seed", "5", "--first-voxel", "0.015", "--checkpoint-every", "3", "-q"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _launch(cmd: list[str]) -> subprocess.Popen:
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=ENV, start_new_session=True)


def _kill_after_mid_epoch_checkpoint(proc: subprocess.Popen, run: Path, epoch_steps: int,
                                     total: int) -> int:
    """SIGKILL the process group as soon as last.pt holds a step inside an epoch; returns
    that step."""
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"training ended before it could be killed: {proc.stderr.read()[-2000:]}")
        try:
            step = load_checkpoint(run / "last.pt")["state"]["step"]
        except (FileNotFoundError, EOFError, RuntimeError):
            step = 0
        if step and step % epoch_steps and step < total:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            return step
        time.sleep(0.02)
    pytest.fail("no mid-epoch checkpoint within 10 minutes")


def _same_weights(a: Path, b: Path) -> None:
    wa, wb = load_checkpoint(a)["model"], load_checkpoint(b)["model"]
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


def _steps_once(run: Path, total: int) -> list[dict]:
    rows = [r for r in read_metrics(run) if "loss" in r]
    assert [r["step"] for r in rows] == list(range(1, total + 1))
    return rows


@pytest.mark.slow
def test_killed_run_resumes_to_the_uninterrupted_weights(synth_pairs, tmp_path):
    shard = str(synth_pairs / "synth/seq-01.h5")
    total = 11  # a kill inside the first epoch, resumed across the epoch's end
    base = [sys.executable, "-m", "p2data_cli.p2net_train", "--shards", shard, "--steps",
            str(total), *ARGS]
    ref = subprocess.run([*base, "--out", str(tmp_path / "ref"), "--keep-every", "7"], env=ENV,
                         capture_output=True, text=True, timeout=600)
    assert ref.returncode == 0, ref.stderr[-2000:]
    # --keep-every keeps a curve's checkpoints: every 7 steps and the last one.
    kept = sorted(p.name for p in (tmp_path / "ref").glob("step-*.pt"))
    assert kept == ["step-11.pt", "step-7.pt"]
    assert load_checkpoint(tmp_path / "ref/step-7.pt")["state"]["step"] == 7
    _same_weights(tmp_path / "ref/step-11.pt", tmp_path / "ref/last.pt")
    run = tmp_path / "cut"
    killed_at = _kill_after_mid_epoch_checkpoint(_launch([*base, "--out", str(run)]), run,
                                                 epoch_steps=8, total=total)
    assert (run / "metrics.jsonl").exists()
    res = subprocess.run([*base, "--out", str(run), "--resume"], env=ENV,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    print(f"killed after the checkpoint at step {killed_at}")
    _same_weights(run / "last.pt", tmp_path / "ref/last.pt")
    # Each step once, with the uninterrupted run's losses.
    assert [r["loss"] for r in _steps_once(run, total)] == \
        [r["loss"] for r in _steps_once(tmp_path / "ref", total)]


@pytest.mark.slow
def test_killed_gloo_run_resumes_on_every_rank(synth_pairs, tmp_path):
    shard = str(synth_pairs / "synth/seq-01.h5")
    total = 8  # 2 ranks x batch 1: 4 global steps per epoch

    def torchrun(port: int, out: Path, *extra: str) -> list[str]:
        return [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                "--master_port", str(port), "-m", "p2data_cli.p2net_train", "--shards", shard,
                "--out", str(out), "--batch-size", "1", "--steps", str(total), *ARGS, *extra]

    ref = subprocess.run(torchrun(29541, tmp_path / "ref"), env=ENV, capture_output=True,
                         text=True, timeout=600)
    assert ref.returncode == 0, ref.stderr[-3000:]
    run = tmp_path / "cut"
    _kill_after_mid_epoch_checkpoint(_launch(torchrun(29542, run)), run, epoch_steps=4,
                                     total=total)
    res = subprocess.run(torchrun(29543, run, "--resume"), env=ENV, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    _same_weights(run / "last.pt", tmp_path / "ref/last.pt")
    _steps_once(run, total)


@pytest.mark.slow
def test_resume_without_a_checkpoint_says_what_is_there(synth_pairs, tmp_path):
    cfg = TrainConfig.from_preset("cpu", shards=(str(synth_pairs / "synth/seq-01.h5"),),
                                  out_dir=tmp_path, steps=2, **{
                                      "data.crop_px": 64, "data.crop_points": True,
                                      "model.point_width": 8, "model.first_voxel_m": 0.015})
    train(cfg)
    (tmp_path / "last.pt").unlink()  # as a kill before the first checkpoint leaves it
    with pytest.raises(FileNotFoundError, match=r"metrics.jsonl \(2 rows\).*without --resume"):
        train(TrainConfig(**{**cfg.__dict__, "resume": True}))
    train(cfg)  # a plain re-run starts again
    assert len(read_metrics(tmp_path)) == 2
