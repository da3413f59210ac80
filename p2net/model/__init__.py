"""P2-Net model: pixel branch, KPConv point branch and its input pyramid, the soft detection
score (training) and the hard detection (keypoints), the typed outputs the loss reads."""
