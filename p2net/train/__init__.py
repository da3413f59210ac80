"""Training: the recipes and TrainConfig (config), the loss (losses), the loop (trainer),
checkpoints, the run folder's records (run_dir), and :func:`train`, the entry (run).

``config`` imports without torch (the CLI shows every option with p2data alone); ``train``
is imported on first use."""

__all__ = ["train"]


def __getattr__(name: str):
    if name == "train":
        from p2net.train.run import train

        return train
    raise AttributeError(f"module 'p2net.train' has no attribute {name!r}")
