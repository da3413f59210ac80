"""Training: the recipes and TrainConfig (config), the loss (losses), the loop (trainer),
checkpoints, the run folder's records (run_dir), and :func:`train`, the entry (run)."""

from p2net.train.run import train

__all__ = ["train"]
