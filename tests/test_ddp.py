"""torchrun -m p2data_cli.p2net_train: 2 gloo processes with batch 1 take the steps of 1
process with batch 2 (same seed), and rank 0 alone writes the run."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from p2net.data.sampling import EpochSampler
from p2net.train.checkpoints import load_checkpoint

# The cpu preset as users run it: quarter-resolution images, 2.5 cm shards, its widths.
ARGS = ["--preset", "cpu", "--seed", "5", "-q"]
#: Tolerances, measured at this preset. After one step the two runs' gradients (Adam's
#: first moment holds them exactly) differ by 7e-4 of their norm: gloo's all-reduce of two
#: per-rank means against one process's mean over two items, a different summation order.
#: After that the runs drift apart as any two runs that differ in rounding do: Adam divides
#: every gradient entry by its own running size, so entries near zero move by +-lr on
#: rounding alone, and by step 3 the gradients differ by 7 % (one process on 1 thread
#: against 2 threads, nothing else changed: 5e-6 after one step, 3 % by step 3). The losses
#: of the 3 steps agree to 2.3e-4. A real divergence (the ranks' items, their samples,
#: the averaging) differs by O(1) from the first step on.
STEP1_GRADIENT_TOLERANCE = 5e-3
LOSS_TOLERANCE = 2e-3


def test_sampler_gives_each_rank_its_slice_of_the_global_batch():
    one = list(EpochSampler(10, seed=1, epoch=2, batch_size=4))
    r0 = list(EpochSampler(10, seed=1, epoch=2, rank=0, world=2, batch_size=2))
    r1 = list(EpochSampler(10, seed=1, epoch=2, rank=1, world=2, batch_size=2))
    assert r0 == one[0:2] + one[4:6] and r1 == one[2:4] + one[6:8]  # last 2 left out
    # from item 4 on: 6 items, one whole global batch of 4, 2 of them for rank 1
    assert len(EpochSampler(10, 1, world=2, rank=1, batch_size=2, start=4)) == 2


def _train(shard: str, out, nproc: int, steps: int) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone",
                "--nproc_per_node", str(nproc)] if nproc > 1 else [sys.executable]
    r = subprocess.run([*launcher, "-m", "p2data_cli.p2net_train", "--shards", shard, "--out",
                        str(out), "--batch-size", str(2 // nproc), "--steps", str(steps),
                        "--keep-every", "1", *ARGS],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]


def _moment(ck: dict) -> torch.Tensor:
    from p2net.model.p2net import ModelConfig, P2Net

    n = len(list(P2Net(ModelConfig.from_dict(ck["model_config"])).parameters()))
    return torch.cat([ck["optimizer"]["state"][k]["exp_avg"].flatten() for k in range(n)])


@pytest.mark.slow
def test_two_gloo_processes_equal_one_process_with_the_whole_batch(synth_root, tmp_path):
    from p2data.config import BuildPairsConfig
    from p2data.stages.pairs import build_pairs

    shard = str(build_pairs(BuildPairsConfig.from_preset(
        "cpu", root=synth_root, scene="synth", out_dir=tmp_path / "pairs",
        sequences=("seq-01",)))[0])
    for name, nproc in (("ddp", 2), ("one", 1)):
        _train(shard, tmp_path / name, nproc, 3)
    # after one step (the checkpoint kept at step 1): Adam's first moment is the gradient
    a = load_checkpoint(tmp_path / "ddp/step-1.pt")
    b = load_checkpoint(tmp_path / "one/step-1.pt")
    ga, gb = _moment(a), _moment(b)
    rel = float((ga - gb).norm() / gb.norm())
    assert float(gb.norm()) > 0 and rel < STEP1_GRADIENT_TOLERANCE, rel
    assert json.loads((tmp_path / "ddp/config.json").read_text())["world_size"] == 2
    la = [r["loss"] for r in _rows(tmp_path / "ddp")]
    lb = [r["loss"] for r in _rows(tmp_path / "one")]
    assert len(la) == len(lb) == 3 and abs(la[0] - lb[0]) <= 1e-5 * abs(lb[0])
    assert max(abs(x - y) / abs(y) for x, y in zip(la, lb, strict=True)) < LOSS_TOLERANCE
    print(f"step-1 gradients: relative difference {rel:.1e}; losses {la} and {lb}")
    # Only rank 0 wrote: one metrics line per step, not two. (A killed gloo run resumed on
    # every rank: tests/test_checkpoints.py.)
    assert len((tmp_path / "ddp/metrics.jsonl").read_text().splitlines()) == 3
    assert (tmp_path / "ddp/init.pt").exists()


def _rows(run) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
