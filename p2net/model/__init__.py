"""P2-Net model: pixel branch, KPConv point branch, detection score."""
