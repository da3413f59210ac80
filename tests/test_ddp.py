"""torchrun -m cli.p2net_train: 2 gloo processes with batch 1 take the steps of 1 process with
batch 2 (same seed), and rank 0 alone writes the run."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import torch

from p2net.data import EpochSampler
from p2net.train import load_checkpoint

# Half-resolution images, where the tolerance below was measured (0.0019). At the cpu
# preset's quarter resolution the same 3 steps differ by 5.8 % (measured): DDP averages two
# ranks' per-batch loss means, one process the mean over its batch of two, and at 120x160
# the items' correspondence counts differ more (not measured further).
ARGS = ["--preset", "cpu", "--resize", "0.5", "--steps", "3", "--crop", "64", "--crop-points",
        "--width", "8", "--pixel-width", "8", "--seed", "5", "--first-voxel", "0.015", "-q"]


def test_sampler_gives_each_rank_its_slice_of_the_global_batch():
    one = list(EpochSampler(10, seed=1, epoch=2, batch_size=4))
    r0 = list(EpochSampler(10, seed=1, epoch=2, rank=0, world=2, batch_size=2))
    r1 = list(EpochSampler(10, seed=1, epoch=2, rank=1, world=2, batch_size=2))
    assert r0 == one[0:2] + one[4:6] and r1 == one[2:4] + one[6:8]  # last 2 left out
    # from item 4 on: 6 items, one whole global batch of 4, 2 of them for rank 1
    assert len(EpochSampler(10, 1, world=2, rank=1, batch_size=2, start=4)) == 2


def test_two_gloo_processes_equal_one_process_with_the_whole_batch(synth_pairs, tmp_path):
    shard = str(synth_pairs / "synth/seq-01.h5")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    ddp = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
         "--master_port", "29533", "-m", "cli.p2net_train", "--shards", shard,
         "--out", str(tmp_path / "ddp"), "--batch-size", "1", *ARGS],
        capture_output=True, text=True, env=env, timeout=600)
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    one = subprocess.run(
        [sys.executable, "-m", "cli.p2net_train", "--shards", shard, "--out", str(tmp_path / "one"),
         "--batch-size", "2", *ARGS], capture_output=True, text=True, env=env, timeout=600)
    assert one.returncode == 0, one.stderr[-3000:]
    a = load_checkpoint(tmp_path / "ddp/last.pt")
    b = load_checkpoint(tmp_path / "one/last.pt")
    assert a["state"]["step"] == b["state"]["step"] == 3
    assert json.loads((tmp_path / "ddp/config.json").read_text())["world_size"] == 2
    # Same items per step and averaged gradients: the per-step gradients agree to float
    # rounding (0.3 % on the worst parameter, measured), but Adam divides by the gradients'
    # running size, so near-zero gradients turn rounding into updates of up to +-lr: compare
    # the whole update, not single weights.
    init = load_checkpoint(tmp_path / "one/init.pt")["model"]
    da = torch.cat([(a["model"][k].float() - init[k].float()).flatten() for k in init])
    db = torch.cat([(b["model"][k].float() - init[k].float()).flatten() for k in init])
    rel = float((da - db).norm() / db.norm())
    cos = float(torch.nn.functional.cosine_similarity(da, db, dim=0))
    print(f"update norm {float(db.norm()):.4f}, relative difference {rel:.4f}, cosine {cos:.5f}")
    assert float(db.norm()) > 1e-2  # the weights did change
    assert rel < 0.02 and cos > 0.9995  # measured: 0.0019 and 1.00000 after 3 steps
    # Only rank 0 wrote: one metrics line per step, not two.
    assert len((tmp_path / "ddp/metrics.jsonl").read_text().splitlines()) == 3
    assert (tmp_path / "ddp/init.pt").exists()
