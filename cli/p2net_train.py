"""`torchrun --nproc_per_node N -m p2data_cli.p2net_train --shards ... --out RUN`: the p2net-train
command in every process of a distributed run (torchrun starts a module, and the CLI is
the only way in; p2net itself never imports cli)."""

from __future__ import annotations

from p2data_cli.p2net import train_main

if __name__ == "__main__":
    train_main()
