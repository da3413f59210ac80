"""Is the detector loss's wrong-sign margin an artefact of near negatives? A checkpoint's
validation statistics on given shards with the correspondences sampled at several
spacings (in safe radii), side by side:

- ``margin``: mean s_p - hardest s_n over the item's other samples (what the detector loss
  is fed; negative = the hardest negative is closer in descriptor space than the positive);
- ``margin_far``: the same with only negatives farther than 4.5 cm from the anchor's point
  (those evaluation counts as wrong matches);
- d_pos / d_neg: descriptor distances of the positives and of the hardest negatives.

    python bench/margin_check.py --checkpoint RUN/last.pt --shards S.h5 ... \\
        [--spacings 1,2,3] [--max-items 100]
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import torch
from torch.utils.data import DataLoader, Subset

from p2net.data.collate import collate
from p2net.data.dataset import ShardPairDataset
from p2net.train.checkpoints import build_model, load_checkpoint
from p2net.train.config import TrainConfig
from p2net.train.trainer import validate

KEYS = ("d_pos", "d_neg", "margin", "margin_far", "accuracy")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--shards", nargs="+", required=True)
    ap.add_argument("--spacings", default="1,2,3")
    ap.add_argument("--max-items", type=int, default=100)
    args = ap.parse_args()
    torch.set_num_threads(2)
    ck = load_checkpoint(args.checkpoint)
    cfg = TrainConfig.from_preset(None, shards=("x",), out_dir=".")
    cfg = replace(cfg, model=type(cfg.model).from_dict(ck["model_config"]),
                  data=replace(cfg.data, **{k: v for k, v in ck["config"]["data"].items()
                                            if k in cfg.data.__dataclass_fields__}),
                  loss=replace(cfg.loss, **ck["config"].get("loss", {})))
    model = build_model(cfg.model, 0)
    model.load_state_dict(ck["model"])
    print(f"{args.checkpoint} (step {ck['state']['step']})\n")
    print("| spacing (safe radii) | " + " | ".join(KEYS) + " |\n|---" * 1 + "|---" * len(KEYS)
          + "|")
    for s in (float(x) for x in args.spacings.split(",")):
        data = replace(cfg.data_config(train=False), spacing=s)
        ds = ShardPairDataset(args.shards, data, cfg.model.pyramid())
        n = min(len(ds), args.max_items)
        step = max(1, len(ds) // n)
        loader = DataLoader(Subset(ds, range(0, len(ds), step)[:n]), batch_size=1,
                            collate_fn=collate)
        v = validate(model, loader, torch.device("cpu"), cfg.loss)
        print(f"| {s:g} | " + " | ".join(f"{v['val_' + k]:.3f}" for k in KEYS) + " |",
              flush=True)


if __name__ == "__main__":
    main()
